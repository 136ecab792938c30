"""The pressure solver's transforms: planned pyFFTW against scipy.fft, the fallback without pyfftw,
and the correction that reads phi unpadded (engine/pressure.py)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pipebed.engine import pressure, wisdom
from pipebed.engine.boundary import PRESSURE, fill_ghosts, fill_velocity_ghosts
from pipebed.engine.grid import Grid
from pipebed.engine.pressure import PoissonSolver, correct, divergence

WALLS = [(), ("y-", "y+"), ("z-", "z+"), ("y-", "y+", "z-", "z+"), ("x-", "x+"),
         ("x-", "x+", "y-", "y+", "z-", "z+")]


def random_rhs(grid: Grid, seed: int = 5) -> np.ndarray:
    rhs = np.random.default_rng(seed).standard_normal(grid.shape)
    return rhs - rhs.mean()


def random_velocity(grid: Grid, walled: np.ndarray, seed: int = 7) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    fields = [grid.zeros() for _ in range(3)]
    for a, f in enumerate(fields):
        f[1:-1, 1:-1, 1:-1] = rng.standard_normal(grid.shape)
        if walled[a]:  # no flow through the walls
            np.moveaxis(f, a, 0)[grid.shape[a]] = 0.0
    fill_velocity_ghosts(*fields, walled)
    return fields


@pytest.mark.parametrize("walls", WALLS)
@pytest.mark.parametrize("lines", [True, False])
def test_planned_fftw_transforms_give_the_scipy_solution(walls, lines):
    """REDFT10/REDFT01 on walled axes and r2c/c2r on periodic ones, with FFTW's missing
    normalisation folded into the lines or the eigenvalues: scipy.fft's phi to 1e-12."""
    pytest.importorskip("pyfftw")
    grid = Grid((24, 18, 14), 0.1, walls)
    rhs = random_rhs(grid)
    fftw = PoissonSolver(grid, lines, backend="fftw")
    ref = PoissonSolver(grid, lines, backend="scipy").solve(rhs)
    for _ in range(2):  # the plans and buffers are reused
        phi = fftw.solve(rhs)
        np.testing.assert_allclose(phi, ref, rtol=0, atol=1e-12 * np.abs(ref).max())
    np.testing.assert_array_equal(rhs, random_rhs(grid))  # without overwrite rhs is kept
    assert fftw.rhs is fftw.plans.real


@pytest.mark.parametrize("walls", [(), ("y-", "y+", "z-", "z+")])
def test_projection_is_the_same_on_both_backends(walls):
    pytest.importorskip("pyfftw")
    grid = Grid((20, 16, 12), 0.1, walls)
    walled = np.array([not p for p in grid.periodic], dtype=np.int64)
    out = {}
    for backend in ("fftw", "scipy"):
        u, v, w = random_velocity(grid, walled)
        p = grid.zeros()
        PoissonSolver(grid, backend=backend).project(u, v, w, p, 1e-3)
        out[backend] = (u, v, w, p)
    for a, b in zip(out["fftw"], out["scipy"], strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12 * np.abs(b).max())


def test_without_pyfftw_the_solver_falls_back_to_scipy(monkeypatch):
    grid = Grid((16, 12, 10), 0.1, ("z-", "z+"))
    rhs = random_rhs(grid)
    monkeypatch.setattr(pressure, "pyfftw", None)
    solver = PoissonSolver(grid)
    assert solver.backend == "scipy" and solver.plans is None
    with pytest.raises(ImportError, match="pyfftw"):
        PoissonSolver(grid, backend="fftw")
    phi = solver.solve(rhs)
    reference = PoissonSolver(grid, lines=False).solve(rhs)
    np.testing.assert_allclose(phi, reference, rtol=0, atol=1e-13 * np.abs(phi).max())
    walled = np.array([not p for p in grid.periodic], dtype=np.int64)
    u, v, w = random_velocity(grid, walled)
    solver.project(u, v, w, grid.zeros(), 1e-3)
    div = np.empty(grid.shape)
    divergence(u, v, w, grid.dx, 1.0, div)
    assert np.abs(div).max() * grid.dx < 1e-12


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_the_lines_give_the_same_bits_in_any_block_of_j_and_z_holds_no_subnormals(dtype):
    """``_solve_lines`` sweeps blocks of consecutive j together: every block size gives the
    bits of one j at a time. The Sherman-Morrison z decays from both ends of the cyclic lines
    (to 1e-60 in the middle of these 120 cells at the largest mu); its values below the
    smallest normal number are 0, no subnormal is left for the products to slow down on."""
    grid = Grid((120, 12, 10), 0.1, (), dtype)
    solver = PoissonSolver(grid)
    tiny = np.finfo(dtype).tiny
    assert not np.any((solver.z != 0) & (np.abs(solver.z) < tiny))
    assert np.any(solver.z == 0)
    rng = np.random.default_rng(4)
    hat = (rng.standard_normal(solver.z.shape) + 1j * rng.standard_normal(solver.z.shape))
    results = []
    for block in (1, 5, 12):
        d = hat.astype(solver._s.dtype)
        pressure._solve_lines(d, solver.inv, solver.z, solver.gamma, solver.fact, solver._h2,
                              solver.cyclic, solver._s, block)
        results.append(d)
    for d in results[1:]:
        np.testing.assert_array_equal(d, results[0])


@pytest.mark.parametrize("walls", WALLS)
def test_the_correction_reads_phi_unpadded_and_fills_the_ghosts_as_fill_ghosts_does(walls):
    """(10)-(11) with phi's neighbour past the last cell taken as its ghost fill would set it
    (periodic image or even mirror), and the ghosts of u, v, w, p filled in the same pass, equal
    the correction on phi padded and filled followed by ``fill_ghosts`` of every field."""
    grid = Grid((9, 7, 6), 0.5, walls)
    walled = np.array([not p for p in grid.periodic], dtype=np.int64)
    phi = np.random.default_rng(3).standard_normal(grid.shape)
    padded = grid.zeros()
    padded[1:-1, 1:-1, 1:-1] = phi
    fill_ghosts(padded, PRESSURE, walled)
    fields = random_velocity(grid, walled)
    p = grid.zeros()
    p[1:-1, 1:-1, 1:-1] = np.random.default_rng(4).standard_normal(grid.shape)
    fill_ghosts(p, PRESSURE, walled)
    expected = [f.copy() for f in (*fields, p)]
    zeta_dt = 0.3
    inner = (slice(1, -1),) * 3
    for a in range(3):
        ahead = [slice(1, -1)] * 3
        ahead[a] = slice(2, None)
        expected[a][inner] -= zeta_dt / grid.dx * (padded[tuple(ahead)] - padded[inner])
    expected[3][inner] += phi
    fill_velocity_ghosts(*expected[:3], walled)
    fill_ghosts(expected[3], PRESSURE, walled)
    for f in (*fields, p):  # stale ghosts on entry: the correction must write every one
        f[0], f[-1], f[:, 0], f[:, -1], f[:, :, 0], f[:, :, -1] = (np.nan,) * 6
    correct(*fields, p, phi, walled, grid.dx, zeta_dt)
    for f, e in zip((*fields, p), expected, strict=True):
        np.testing.assert_allclose(f, e, rtol=0, atol=1e-14)


PLANNED = """
import hashlib
import numpy as np
from pipebed.engine.pressure import PlannedTransforms
plans = PlannedTransforms((160, 96, 96), (), (1, 2), 1)
plans.real[...] = np.random.default_rng(0).standard_normal(plans.real.shape)
print(hashlib.sha1(plans.forward().tobytes()).hexdigest())
"""


def in_fresh_process(script: str, *args: str, wisdom_file: Path | str) -> list[str]:
    """The words ``script`` prints, run in a new interpreter on one thread with
    ``wisdom_file`` as the machine's wisdom file."""
    env = {**os.environ, "NUMBA_NUM_THREADS": "1", wisdom.ENV: str(wisdom_file)}
    return subprocess.run([sys.executable, "-c", script, *args], check=True,
                          capture_output=True, text=True, env=env).stdout.split()


@pytest.mark.skipif(pressure.pyfftw is None, reason="pyfftw is not installed")
def test_fresh_processes_plan_alike_through_the_machines_wisdom_file(tmp_path):
    """The planner times candidate plans (FFTW_MEASURE), which gave different round-off in one
    of three fresh processes on the loaded machine: the first process writes the machine's
    wisdom file and the others plan from it, so every one rounds off the same way."""
    assert pressure.PLANNER == "FFTW_MEASURE"
    path = tmp_path / "fftw-wisdom"
    runs = [in_fresh_process(PLANNED, wisdom_file=path) for _ in range(4)]
    assert len({tuple(r) for r in runs}) == 1, runs
    assert wisdom.read_file(path) is not None


RESUMED = """
import hashlib
import sys
import numpy as np
from pipebed.engine import pressure, wisdom
from pipebed.engine.boundary import fill_velocity_ghosts
from pipebed.engine.scene import Scene
from pipebed.engine.simulation import Simulation
mode, checkpoint, pressure.PLANNER = sys.argv[1:]
sim = Simulation(Scene.model_validate({
    "fluid": {"density": 1000.0, "kinematic_viscosity": 1e-6},
    "domain": {"kind": "pipe", "diameter": 5e-3, "length": 1.2e-2, "box_width": 6e-3},
    "flow": {"bulk_velocity": 0.18}, "gravity": [0, 0, 0],
    "numerics": {"dx": 2.5e-4, "dt": 3e-4}, "run": {"steps": 4}}))
def fields():
    return hashlib.sha1(b"".join(getattr(sim, f).tobytes() for f in "uvwp")).hexdigest()
def transform():  # the round-off of the forward transforms as planned
    plans = sim.pressure.plans
    plans.real[...] = np.random.default_rng(0).standard_normal(plans.real.shape)
    return hashlib.sha1(plans.forward().tobytes()).hexdigest()
if mode == "whole":  # 4 steps from a random flow (a phi to solve for), the checkpoint after 2
    rng = np.random.default_rng(1)
    for f in (sim.u, sim.v, sim.w):
        f[1:-1, 1:-1, 1:-1] += 0.01 * rng.standard_normal(sim.grid.shape)
    fill_velocity_ghosts(sim.u, sim.v, sim.w, sim.walled)
    sim.run_steps(2)
    np.savez(checkpoint, **sim.state_arrays())
    sim.run_steps(2)
    print(fields(), transform())
if mode == "resume":  # the last 2 steps from the checkpoint, on the machine's plans first
    own, machines = transform(), sim.pressure.plans.wisdom
    with np.load(checkpoint) as data:
        state = {k: data[k] for k in data.files}
    sim.load_state(state)
    saved = wisdom.decode(state["pressure.wisdom"])
    rebuilt = machines != saved and sim.pressure.plans.wisdom == saved
    after = transform()
    sim.run_steps(2)
    print(fields(), own, after, rebuilt)
"""


@pytest.mark.skipif(pressure.pyfftw is None, reason="pyfftw is not installed")
def test_a_run_resumed_in_a_fresh_process_plans_from_its_checkpoints_wisdom(tmp_path):
    """The pipe (48 x 24 x 24) run 4 steps in one process, and resumed after 2 from its
    checkpoint in another, whose machine wisdom file holds other wisdom for the same transforms
    (FFTW_PATIENT's or FFTW_EXHAUSTIVE's, made in a third process ("plan"), which a measuring
    planner takes): the resumed run rebuilds its plans from the checkpoint's wisdom, its
    transforms then round off as the first process's, and it ends bit for bit where the
    unbroken run ended.

    The other wisdom is made again until its plans round off differently from the first
    process's, so that the resumed run would have drifted on the machine's plans; a machine
    whose patient planners pick the measuring planner's plans each time (CI's did, in six
    tries) checks the rebuild by the plans' wisdom and round-off alone."""
    checkpoint = tmp_path / "checkpoint.npz"
    whole, transform = in_fresh_process(RESUMED, "whole", str(checkpoint), "FFTW_MEASURE",
                                        wisdom_file=tmp_path / "first")
    for attempt in range(4):
        foreign = tmp_path / f"other-{attempt}"
        in_fresh_process(RESUMED, "plan", str(checkpoint),
                         ("FFTW_PATIENT", "FFTW_EXHAUSTIVE")[attempt % 2], wisdom_file=foreign)
        resumed, own, after, rebuilt = in_fresh_process(
            RESUMED, "resume", str(checkpoint), "FFTW_MEASURE", wisdom_file=foreign)
        assert rebuilt == "True", "the plans were not rebuilt from the checkpoint's wisdom"
        assert after == transform
        assert resumed == whole
        if own != transform:  # the machine's plans do round off differently
            break


@pytest.mark.skipif(pressure.pyfftw is None, reason="pyfftw is not installed")
def test_the_wisdom_file_is_replaced_atomically_and_a_corrupt_or_foreign_one_is_ignored(
        tmp_path, monkeypatch):
    path = tmp_path / "fftw-wisdom"
    known = pressure.pyfftw.export_wisdom()
    wisdom.write_file(path, known)
    assert wisdom.read_file(path) == known
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no temporary file left
    path.write_bytes(b"pipebed fftw wisdom: another machine\n" + b"\0".join(known))
    assert wisdom.read_file(path) is None
    path.write_bytes(b"\xff\x00 not wisdom")
    assert wisdom.read_file(path) is None
    path.write_bytes(wisdom.machine() + b"\n(fftw-3 garbage\0(\0)")  # FFTW refuses the texts
    monkeypatch.setenv(wisdom.ENV, str(path))
    monkeypatch.setattr(wisdom, "_read", False)  # as in a fresh process: it reads the file first
    grid = Grid((8, 22, 26), 0.1)
    with wisdom.alone((b"", b"", b"")):  # and knows no wisdom before
        solver = PoissonSolver(grid)
        assert wisdom.read_file(path) == pressure.pyfftw.export_wisdom()  # replaced by good
    phi = solver.solve(random_rhs(grid))
    reference = PoissonSolver(grid, backend="scipy").solve(random_rhs(grid))
    np.testing.assert_allclose(phi, reference, rtol=0, atol=1e-12 * np.abs(phi).max())


def entries(known: wisdom.Wisdom) -> list[bytes]:
    """The lines of wisdom texts, sorted (FFTW exports its table in no fixed order)."""
    return sorted(b"".join(known).splitlines())


@pytest.mark.skipif(pressure.pyfftw is None, reason="pyfftw is not installed")
def test_a_checkpoints_wisdom_rebuilds_the_plans_or_warns_where_it_cannot():
    """Wisdom that is the plans' own changes nothing; another's rebuilds them from it alone
    (the process's wisdom left as it was); wisdom that does not know the transforms warns and
    plans afresh; a checkpoint without wisdom (a device run's) keeps the plans."""
    grid = Grid((12, 14, 10), 0.1, ("y-", "y+"))
    solver = PoissonSolver(grid)
    rhs = random_rhs(grid)
    phi = solver.solve(rhs)
    state = solver.state_arrays()
    plans = solver.plans._forward
    solver.load_state(state)
    assert solver.plans._forward is plans
    solver.load_state({})
    assert solver.plans._forward is plans
    process = pressure.pyfftw.export_wisdom()
    other = PoissonSolver(grid)
    other.plans.wisdom = pressure.pyfftw.export_wisdom()[:2] + (b"",)
    other.load_state(state)
    assert other.plans.wisdom == solver.plans.wisdom
    assert other.plans._forward is not plans
    assert entries(pressure.pyfftw.export_wisdom()) == entries(process)
    np.testing.assert_array_equal(other.solve(rhs), phi)
    with pytest.warns(UserWarning, match="planned afresh"):
        other.load_state({"wisdom": wisdom.encode((b"", b"", b""))})
    np.testing.assert_allclose(other.solve(rhs), phi, rtol=0, atol=1e-12 * np.abs(phi).max())


SPIN = """
import os
import pipebed.engine
print(os.environ["GOMP_SPINCOUNT"])
"""


def test_the_engine_lets_idle_openmp_threads_sleep_unless_told_otherwise():
    """FFTW's and Numba's OpenMP threads take turns on the cores: the engine's import sets
    GOMP_SPINCOUNT=0 before either runtime starts (a value set beforehand is kept)."""
    env = {k: v for k, v in os.environ.items() if k != "GOMP_SPINCOUNT"}
    for given, expected in ((None, "0"), ("300000", "300000")):
        run_env = env if given is None else {**env, "GOMP_SPINCOUNT": given}
        out = subprocess.run([sys.executable, "-c", SPIN], check=True, capture_output=True,
                             text=True, env=run_env).stdout.split()
        assert out == [expected]
