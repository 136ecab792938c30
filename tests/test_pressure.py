"""The pressure solver's transforms: planned pyFFTW against scipy.fft, the fallback without pyfftw,
and the correction that reads phi unpadded (engine/pressure.py)."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from pipebed.engine import pressure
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


@pytest.mark.skipif(pressure.pyfftw is None, reason="pyfftw is not installed")
def test_planned_transforms_give_the_same_bits_in_every_process():
    """A resumed run repeats the interrupted one bit for bit only if its transforms round off the
    same way: the plans are chosen without timing (FFTW_ESTIMATE). With FFTW_MEASURE the same
    transform gave different round-off in one of three fresh processes on the loaded machine,
    none of eight when it was quieter: this catches a timed planner only sometimes."""
    runs = [subprocess.run([sys.executable, "-c", PLANNED], check=True, capture_output=True,
                           text=True, env={**os.environ, "NUMBA_NUM_THREADS": "1"}).stdout
            for _ in range(4)]
    assert len(set(runs)) == 1, runs
