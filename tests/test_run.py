"""Running scenes into stores: the paper cases end to end, the store contract, resume, stats."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import xarray as xr
import zarr

from pipebed.engine import Cancelled, Scene, run
from pipebed.engine.stats import ParticleStatistics, bed_height
from pipebed.engine.store import ResultStore, read_attrs

COARSE = ["run.steps=150", "run.output_interval=2e-3", "run.average_from_t_star=0.0"]
CELLS = {"case1": 6, "case2": 6, "case3": 8}
"""Coarse grids: case 3's small spheres need 4 cells (8 per large diameter)."""


def open_group(store: Path, group: str | None = None) -> xr.Dataset:
    return xr.open_zarr(store, group=group, consolidated=False)


@pytest.mark.parametrize("case", ["case1", "case2", "case3"])
def test_paper_case_runs_and_store_follows_the_contract(scenes_dir, tmp_path, case):
    scene = Scene.from_file(scenes_dir / f"{case}.toml",
                            COARSE + [f"numerics.cells_per_diameter={CELLS[case]}"])
    out = tmp_path / f"{case}.zarr"
    summary = run(scene, out)
    assert summary["steps"] == 150
    root = open_group(out)
    n = root.sizes["frame"]
    assert n >= 3 and "time" in root and "step" in root
    attrs = read_attrs(zarr.open_group(str(out), mode="r"))
    assert attrs["scene"]["name"] == case and attrs["status"] == "finished"
    assert {"fluid", "pipe_wall", "flow_rate_control", "ibm", "particle_contacts"} <= set(
        attrs["models"])
    assert attrs["code_version"] and attrs["units"]["position"] == "m"
    particles = open_group(out, "particles")
    n_p = sum(scene.derived().counts_random.values())
    for name in ("position", "velocity", "angular_velocity", "hydrodynamic_force"):
        assert particles[name].dims == ("frame", "particle", "xyz")
        assert particles[name].shape == (n, n_p, 3)
        assert np.isfinite(particles[name].values).all()
    assert particles["diameter"].dims == ("particle",)
    assert particles["species"].dims == ("particle",)
    series = open_group(out, "series")
    names = {"pressure_gradient", "flow_rate", "kinetic_energy", "bed_height", "particle_flux"}
    names |= {f"mean_velocity_{s.name}" for s in scene.species}
    assert names <= set(series.data_vars)
    assert all(series[v].sizes["frame"] == n for v in series.data_vars)
    q = series["flow_rate"].values[1:]
    target = scene.flow.bulk_velocity * math.pi * scene.domain.diameter**2 / 4.0
    assert np.abs(q / target - 1.0).max() < 1e-10
    stats = open_group(out, "stats")
    assert stats["concentration"].dims == ("species", "y", "z")
    n_yz = scene.derived().grid[1]
    assert stats["concentration"].shape == (len(scene.species), n_yz, n_yz)
    assert stats["streamwise_velocity"].dims == ("species", "y", "z")
    pos = particles["position"].values[-1]
    r = np.hypot(pos[:, 1] - 3e-3, pos[:, 2] - 3e-3) + particles["diameter"].values / 2
    assert r.max() < 2.5e-3 * 1.01, "a particle left the pipe"


def test_chord_maps_integrate_to_the_particle_volume_and_velocity():
    dx, length = 1e-4, 2e-3
    stats = ParticleStatistics(2, (40, 40), dx, length, vertical=2, strip=1e-3, floor=0.0)
    pos = np.array([[1e-3, 2e-3, 2e-3], [0.5e-3, 1.2e-3, 3e-3]])
    vel = np.array([[0.3, 0, 0], [0.1, 0, 0]])
    radius = np.array([5e-4, 2.5e-4])
    species = np.array([0, 1], dtype=np.int32)
    stats.sample(pos, vel, radius, species, accumulate=True)
    for s in range(2):
        volume = stats.concentration[s].sum() * dx * dx * length
        assert volume == pytest.approx(4 / 3 * math.pi * radius[s] ** 3, rel=2e-3)
    u = stats.mean_streamwise_velocity()
    assert np.nanmax(np.abs(u[0] - 0.3)) < 1e-12 and np.nanmax(np.abs(u[1] - 0.1)) < 1e-12
    assert np.isnan(u[0, 0, 0])


def test_bed_height_of_a_layer():
    """A layer of solid fraction 0.5 up to 1.3 mm above the floor, dilute above."""
    dx = 1e-4
    total = np.zeros((30, 30))
    z = (np.arange(30) + 0.5) * dx
    total[:, z < 1.3e-3] = 0.5
    total[:, (z > 1.3e-3) & (z < 2e-3)] = 0.05
    assert bed_height(total, dx, 2, 1e-3, 0.0) == pytest.approx(1.3e-3, abs=1e-9)
    assert bed_height(total.T.copy(), dx, 1, 1e-3, 2e-4) == pytest.approx(1.1e-3, abs=1e-9)
    assert bed_height(np.zeros((30, 30)), dx, 2, 1e-3, 0.0) == 0.0


def read_all(store: Path) -> dict[str, np.ndarray]:
    """Every array of the store, as readers see it (its consolidated metadata)."""
    g = zarr.open_group(str(store), mode="r")
    out = {}

    def walk(group, prefix):
        for name, arr in group.arrays():
            out[prefix + name] = arr[...]
        for name, sub in group.groups():
            walk(sub, prefix + name + "/")
    walk(g, "")
    return out


def small_case(scenes_dir: Path, steps: int = 40) -> Scene:
    return Scene.from_file(scenes_dir / "case3.toml", [
        "numerics.cells_per_diameter=8", "domain.length=1e-2", f"run.steps={steps}",
        "run.output_interval=1e-3",
        "run.field_interval=2e-3", "run.average_from_t_star=0.0"])


def test_resume_is_bit_identical(scenes_dir, tmp_path):
    scene = small_case(scenes_dir)
    run(scene, tmp_path / "whole.zarr")
    calls = {"n": 0}

    def stop_halfway() -> bool:
        calls["n"] += 1
        return calls["n"] > 21

    with pytest.raises(Cancelled):
        run(scene, tmp_path / "split.zarr", should_stop=stop_halfway)
    assert zarr.open_group(str(tmp_path / "split.zarr")).attrs["status"] == "cancelled"
    run(scene, tmp_path / "split.zarr", resume=True)
    whole, split = read_all(tmp_path / "whole.zarr"), read_all(tmp_path / "split.zarr")
    assert whole.keys() == split.keys()
    for key in whole:
        np.testing.assert_array_equal(whole[key], split[key], err_msg=key)


def test_existing_store_is_refused_and_resume_needs_a_store(scenes_dir, tmp_path):
    scene = small_case(scenes_dir, steps=2)
    run(scene, tmp_path / "a.zarr")
    with pytest.raises(FileExistsError):
        run(scene, tmp_path / "a.zarr")
    run(scene, tmp_path / "a.zarr", overwrite=True)
    with pytest.raises(FileNotFoundError):
        run(scene, tmp_path / "missing.zarr", resume=True)
    other = Scene.from_file(scenes_dir / "case3.toml", [
        "numerics.cells_per_diameter=8", "domain.length=1e-2", "run.steps=2",
        "run.output_interval=1e-3", "run.field_interval=2e-3", "run.average_from_t_star=0.0",
        "run.seed=2"])
    with pytest.raises(ValueError, match="another scene.*may change only run.t_end"):
        run(other, tmp_path / "a.zarr", resume=True)


DT_STAR = 0.003
"""The fixed step of the continuation tests in bulk time units (dt = 0.003 D / U_b)."""


def continuation_case(scenes_dir: Path, t_star_end: float) -> Scene:
    dt = DT_STAR * 5e-3 / 0.1839
    return Scene.from_file(scenes_dir / "case3.toml", [
        "numerics.cells_per_diameter=8", "domain.length=1e-2", f"numerics.dt={dt!r}",
        f"run.t_star_end={t_star_end}", f"run.output_interval={5 * dt!r}",
        f"run.field_interval={10 * dt!r}", "run.average_from_t_star=0.0"])


def test_a_finished_run_continues_to_a_later_end_bit_for_bit(scenes_dir, tmp_path):
    """Run to t* = 0.06 (20 steps), continue with --resume --set run.t_star_end=0.12: the store
    is the unbroken run's to t* = 0.12, bit for bit (the first end falls on a step and a frame)."""
    run(continuation_case(scenes_dir, 0.12), tmp_path / "whole.zarr")
    first = run(continuation_case(scenes_dir, 0.06), tmp_path / "split.zarr")
    assert first["steps"] == 20
    scene_file = tmp_path / "scene.json"
    scene_file.write_text(continuation_case(scenes_dir, 0.06).to_json())
    env = {**os.environ, "NUMBA_NUM_THREADS": os.environ.get("NUMBA_NUM_THREADS", "2")}
    subprocess.run([sys.executable, "-m", "pipebed.cli", "run", str(scene_file), "--quiet",
                    "--out", str(tmp_path / "split.zarr"), "--resume",
                    "--set", "run.t_star_end=0.12"], check=True, env=env, capture_output=True)
    whole, split = read_all(tmp_path / "whole.zarr"), read_all(tmp_path / "split.zarr")
    assert whole.keys() == split.keys() and len(whole["time"]) == 9
    for key in whole:
        np.testing.assert_array_equal(whole[key], split[key], err_msg=key)
    attrs = read_attrs(zarr.open_group(str(tmp_path / "split.zarr"), mode="r"))
    assert attrs["scene"]["run"]["t_star_end"] == 0.12 and attrs["status"] == "finished"
    assert attrs["summary"]["steps"] == 40


def test_a_run_that_ended_inside_a_step_continues_to_the_same_end(scenes_dir, tmp_path):
    """An end inside a step shortens that step; continued, the run takes one step more than the
    unbroken one and ends at the same time, the particles where the unbroken run has them up to
    the time error of the one shortened step, grown by 40 steps of contacts (5e-7 m here; not bit
    for bit)."""
    whole = run(continuation_case(scenes_dir, 0.12), tmp_path / "whole.zarr")
    run(continuation_case(scenes_dir, 0.0615), tmp_path / "split.zarr")
    split = run(continuation_case(scenes_dir, 0.12), tmp_path / "split.zarr", resume=True)
    assert split["steps"] == whole["steps"] + 1
    assert split["t"] == pytest.approx(whole["t"], rel=1e-12)
    a = open_group(tmp_path / "whole.zarr", "particles")["position"].values[-1]
    b = open_group(tmp_path / "split.zarr", "particles")["position"].values[-1]
    assert 0 < np.abs(a - b).max() < 1e-2 * 2.5e-4  # below a hundredth of a small radius


SIGNAL_HOOK = """
import os, signal, sys, time
import pipebed.engine.simulation, pipebed.engine.store
from pipebed import engine
from pipebed.cli import main

kind, at = os.environ["PIPEBED_TEST_SIGNAL"].split(":")
at = int(at)
signal.signal(signal.SIGINT, signal.default_int_handler)  # a background job inherits SIG_IGN
stage, checkpoint = engine.simulation.Simulation.stage, engine.store.ResultStore.write_checkpoint
first_checkpoint = []

def write_checkpoint(self, state, meta):
    checkpoint(self, state, meta)
    first_checkpoint.append(meta["step"])

def signalling_stage(self, k, dt):
    stage(self, k, dt)
    if kind == "SIGKILL":  # slow until the first periodic checkpoint, killed `at` steps after it
        if not first_checkpoint:
            time.sleep(0.01)
        elif self.step_count == first_checkpoint[0] + at and k == 1:
            os.kill(os.getpid(), signal.SIGKILL)
    elif self.step_count + 1 == at and k == 1:
        os.kill(os.getpid(), getattr(signal, kind))

engine.simulation.Simulation.stage = signalling_stage
engine.store.ResultStore.write_checkpoint = write_checkpoint
sys.exit(main())
"""
"""Runs `pipebed run` (engine.cli.main) with a hook that sends the process a signal in the
middle of a step (between RK stages 2 and 3): SIGINT or SIGTERM during step N, or SIGKILL N
steps after the first periodic checkpoint, the steps slowed until that checkpoint so it comes
before the end. The hook only signals: the run itself is the CLI's."""


@pytest.fixture(scope="module")
def cli_runs(scenes_dir, tmp_path_factory):
    """The scene of the signal tests and its unbroken run, from `pipebed run`."""
    base = tmp_path_factory.mktemp("signals")
    scene_file = base / "scene.json"
    scene_file.write_text(small_case(scenes_dir, steps=60).to_json())
    env = {**os.environ, "NUMBA_NUM_THREADS": os.environ.get("NUMBA_NUM_THREADS", "2")}
    cmd = [sys.executable, "-m", "pipebed.cli", "run", str(scene_file), "--quiet"]
    subprocess.run(cmd + ["--out", str(base / "whole.zarr")], check=True, env=env,
                   capture_output=True)
    return base, cmd, env


def signalled_run(cli_runs, name: str, hook: str, extra: list[str]) -> tuple[Path, int]:
    base, cmd, env = cli_runs
    out = base / f"{name}.zarr"
    hooked = [sys.executable, "-c", SIGNAL_HOOK, *cmd[3:]]
    proc = subprocess.run(hooked + ["--out", str(out), *extra], env=env | {
        "PIPEBED_TEST_SIGNAL": hook}, capture_output=True, timeout=600)
    return out, proc.returncode


def resume_and_compare(cli_runs, out: Path, extra: list[str]) -> None:
    base, cmd, env = cli_runs
    subprocess.run(cmd + ["--out", str(out), "--resume", *extra], check=True, env=env,
                   capture_output=True)
    assert zarr.open_group(str(out), mode="r").attrs["status"] == "finished"
    whole, resumed = read_all(base / "whole.zarr"), read_all(out)
    assert whole.keys() == resumed.keys()
    assert resumed["time"].shape == whole["time"].shape, "frame count"
    for key in whole:
        np.testing.assert_array_equal(whole[key], resumed[key], err_msg=key)


@pytest.mark.parametrize("name", ["SIGINT", "SIGTERM"])
def test_signal_mid_step_stops_at_the_step_boundary_and_resumes_bit_identically(cli_runs, name):
    """The signal arrives between stages of step 21 (no periodic checkpoint before): the run
    finishes that step, checkpoints at its end, exits with status 130, and the resumed run
    gives every frame, series and position of the unbroken run."""
    out, rc = signalled_run(cli_runs, name.lower(), f"{name}:21", [])
    assert rc == 130, f"exit status {rc}"
    root = zarr.open_group(str(out), mode="r")
    assert root.attrs["status"] == "interrupted"
    _, meta = ResultStore.open(out).read_checkpoint()
    assert meta["step"] == 21, "the checkpoint is not at the end of the step the signal hit"
    assert root["time"].shape[0] < read_all(cli_runs[0] / "whole.zarr")["time"].shape[0]
    resume_and_compare(cli_runs, out, [])


def test_killed_run_resumes_to_the_same_result(cli_runs):
    """SIGKILL mid-step 5 steps after the first periodic checkpoint: resume from that
    checkpoint (the frames written after it are dropped) gives the unbroken run."""
    extra = ["--set", "run.checkpoint_interval=0.2"]
    out, rc = signalled_run(cli_runs, "killed", "SIGKILL:5", extra)
    assert rc == -signal.SIGKILL, f"the run was not killed (exit status {rc})"
    _, meta = ResultStore.open(out).read_checkpoint()
    assert 0 < meta["step"] < 60
    assert xr.open_zarr(out, consolidated=False).sizes["frame"] >= meta["n_frames"]
    resume_and_compare(cli_runs, out, extra)


def test_guard_stops_a_blow_up_and_keeps_the_state_before(scenes_dir, tmp_path):
    from pipebed.engine import Simulation, SimulationError

    scene = Scene.from_file(scenes_dir / "poiseuille.toml", ["run.steps=5", "domain.length=5e-4"])
    sim = Simulation(scene)
    sim.step()
    before = sim.u.copy()
    sim.v[3, 20, 20] = np.nan
    v_before = sim.v.copy()
    with pytest.raises(SimulationError, match=r"step 2, t = .* field .*v.* not finite"):
        sim.step()
    assert sim.step_count == 1
    np.testing.assert_array_equal(sim.u, before)
    np.testing.assert_array_equal(np.isnan(sim.v), np.isnan(v_before))


def test_guard_stops_a_runaway_sphere_and_one_that_left_the_pipe(scenes_dir):
    """A sphere's velocity is checked like the fluid's (before, a sphere at 1e30 m/s stepped on
    with finite fields, the time step shrinking to nothing), and its centre must stay inside."""
    from pipebed.engine import Simulation, SimulationError

    sim = Simulation(Scene.from_file(scenes_dir / "first.toml"))
    sim.step()
    sim.particles.velocity[3] = 1e30
    position = sim.particles.position.copy()
    with pytest.raises(SimulationError, match=r"step 2, .* velocity of particle 3 runs away"):
        sim.step()
    assert sim.step_count == 1
    np.testing.assert_array_equal(sim.particles.position, position)
    sim.particles.velocity[3] = 0.0
    sim.particles.position[5, 1] = sim.wall.centre[0] + 1.01 * sim.wall.radius
    assert "particle 5 left the pipe" in sim._particle_trouble(1.0)
    sim.particles.position[5, 1] = np.nan
    assert "particle 5 is not finite" in sim._particle_trouble(1.0)


def test_adapted_time_step_still_stops_at_the_scene_end_time(scenes_dir, tmp_path):
    """With the CFL-adapted dt below its cap (the start-up of spheres at rest in a developed flow
    is faster than 2 U_b), the run takes more steps than the estimate and ends exactly at
    t_star_end, not at the estimated step count; the progress reaches 1 there."""
    data = Scene.from_file(scenes_dir / "case1.toml").model_dump(exclude_none=True)
    data["numerics"] = {"cells_per_diameter": 6, "cfl": 0.5}
    data["run"]["t_star_end"] = 0.3
    scene = Scene.model_validate(data)
    reports = []
    summary = run(scene, tmp_path / "adapted.zarr", progress=reports.append)
    d = scene.derived()
    assert summary["t_star"] == pytest.approx(0.3, rel=1e-12)
    assert summary["steps"] > d.n_steps, "dt did not adapt below its cap: the test is moot"
    assert reports[-1].fraction == 1.0 and reports[-1].n_steps == summary["steps"]
