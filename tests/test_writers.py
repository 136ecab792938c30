"""The output writers and their schedules (engine/writers.py): a step and a time schedule write
exactly the frames they should, a wall-clock schedule writes checkpoints, writers of one
dimension share a schedule, and the step loop writes nothing itself."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import xarray as xr

from pipebed.engine import Scene, Simulation
from pipebed.engine.reference import two_grains
from pipebed.engine.run import _create, advance
from pipebed.engine.stats import ParticleStatistics
from pipebed.engine.store import ResultStore
from pipebed.engine.writers import (
    CheckpointWriter,
    FieldWriter,
    Output,
    ParticleWriter,
    SeriesWriter,
    StatisticsWriter,
    StepInterval,
    TimeInterval,
    WallInterval,
    WallTime,
)

DT = 2.5e-4
STEPS = 11


def scene(steps: int = STEPS) -> Scene:
    """A periodic box of 12^3 cells with two spheres and a bulk flow, on a fixed time step."""
    return Scene.model_validate(two_grains("writers", numerics={"dt": DT},
                                           run={"steps": steps, "field_interval": 1.0}))


def fired(schedule, times: list[float]) -> list[int]:
    """The steps at which ``schedule`` fires over a run at ``times`` (one per step, from 0)."""
    out = []
    for step, t in enumerate(times):
        sim = SimpleNamespace(t=t, step_count=step)
        if schedule.due(sim, last=step == len(times) - 1):
            out.append(step)
            schedule.advance(sim)
    return out


def test_step_schedule_fires_every_n_steps_from_the_start_and_at_the_last():
    assert fired(StepInterval(3), [0.1 * k for k in range(11)]) == [0, 3, 6, 9, 10]
    assert fired(StepInterval(1), [0.0, 1.0, 2.0]) == [0, 1, 2]
    with pytest.raises(ValueError, match="at least 1"):
        StepInterval(0)


def test_time_schedule_fires_at_the_first_step_reaching_each_time():
    """Steps of 0.1 s summed (not exactly 0.5, 1.0): every 0.25 s is the first step at or past
    it, within the schedule's relative tolerance, and the last step."""
    times = [0.0]
    for _ in range(11):
        times.append(times[-1] + 0.1)
    assert fired(TimeInterval(0.25), times) == [0, 3, 5, 8, 10, 11]
    # a step that jumps past several output times fires once
    assert fired(TimeInterval(0.25), [0.0, 0.6, 0.7, 0.8]) == [0, 1, 3]


def test_wall_schedule_fires_on_the_clock_only():
    now = [0.0]
    schedule = WallInterval(2.5, clock=lambda: now[0])
    steps = []
    for step in range(1, 11):
        now[0] = float(step)
        sim = SimpleNamespace(t=0.0, step_count=step)
        if schedule.due(sim, last=step == 10):
            steps.append(step)
            schedule.advance(sim)
    assert steps == [3, 6, 9]


def new_run(tmp_path: Path, steps: int = STEPS) -> tuple[Simulation, ResultStore]:
    sim = Simulation(scene(steps))
    return sim, _create(sim, tmp_path / "run.zarr", overwrite=False)


def test_step_and_time_schedules_write_exactly_their_frames(tmp_path):
    """Frames (series and particles) every 4 steps, fluid snapshots every 2.5 dt: the store holds
    the frames of steps 0, 4, 8 and the last (11), the snapshots of 0, 3, 5, 8, 10 and 11, in
    every group of each dimension, with their simulated times."""
    sim, store = new_run(tmp_path)
    frames = StepInterval(4)
    stats = ParticleStatistics.for_simulation(sim)
    output = Output(store, [StatisticsWriter(store, frames, stats, 0.0),
                            SeriesWriter(store, frames, ["grain"], stats, 0.0),
                            ParticleWriter(store, frames),
                            FieldWriter(store, TimeInterval(2.5 * DT))])
    output.write_due(sim)
    advance(sim, output)
    for group in (None, "particles", "series"):
        ds = xr.open_zarr(store.path, group=group)
        np.testing.assert_array_equal(ds["step"].values, [0, 4, 8, 11])
        np.testing.assert_allclose(ds["time"].values, DT * np.array([0, 4, 8, 11]), rtol=1e-12)
    particles = xr.open_zarr(store.path, group="particles")
    assert particles["position"].shape == (4, 2, 3)
    series = xr.open_zarr(store.path, group="series")
    np.testing.assert_allclose(series["mean_velocity_grain"].values[-1],
                               sim.particles.velocity[:, 0].mean(), rtol=1e-14)
    fields = xr.open_zarr(store.path, group="fields")
    np.testing.assert_array_equal(fields["step"].values, [0, 3, 5, 8, 10, 11])
    assert fields["u"].shape == (6, 12, 12, 12)


def test_wall_clock_schedule_writes_checkpoints(tmp_path):
    """A checkpoint every 2.5 s of a clock that ticks 1 s a step: at steps 3, 6 and 9, each
    holding the state of its step, the frame count then and the frame schedule past it (at
    step 6 a frame is written too: a resume must not write it again)."""
    sim, store = new_run(tmp_path)
    now = [0.0]
    wall = WallTime(clock=lambda: now[0])
    frames = StepInterval(2)
    stats = ParticleStatistics.for_simulation(sim)
    writers = [StatisticsWriter(store, frames, stats, 0.0),
               SeriesWriter(store, frames, ["grain"], stats, 0.0), ParticleWriter(store, frames)]
    checkpoints = CheckpointWriter(store, WallInterval(2.5, wall.clock), writers, wall)
    output = Output(store, [*writers, checkpoints], wall)
    written = []
    store_write = store.write_checkpoint

    def spy(state: dict[str, np.ndarray], meta: dict[str, float]) -> None:
        written.append({**meta, "next_frame": int(state["output.series.schedule"][0])})
        store_write(state, meta)

    store.write_checkpoint = spy
    output.write_due(sim)
    while sim.proceed():
        sim.step()
        now[0] += 1.0
        output.write_due(sim, last=not sim.proceed())
    assert [m["step"] for m in written] == [3, 6, 9]
    assert [m["n_frames"] for m in written] == [2, 4, 5]  # frames of steps 0, 2, 4, 6, 8
    assert [m["next_frame"] for m in written] == [4, 8, 10]
    assert [m["wall_s"] for m in written] == [3.0, 6.0, 9.0]
    state, meta = store.read_checkpoint()
    assert int(state["step"][0]) == 9 and meta["n_frames"] == 5
    with pytest.raises(ValueError, match="checkpoint writer comes last"):
        Output(store, [checkpoints, *writers])


def test_writers_of_one_dimension_share_one_schedule(tmp_path):
    store = SimpleNamespace()
    with pytest.raises(ValueError, match="'frame' dimension must share one schedule"):
        Output(store, [SeriesWriter(store, StepInterval(2), [], None, 0.0),
                       ParticleWriter(store, StepInterval(2))])


def tree(path: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(path)): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in path.rglob("*") if p.is_file()}


def test_the_loop_writes_nothing_itself(tmp_path):
    """With no writers the loop steps to the end and leaves the store as it was made: no frame,
    no checkpoint, not a file touched; without a store at all it runs the same."""
    sim, store = new_run(tmp_path, steps=4)
    before = tree(store.path)
    advance(sim, Output(store, []))
    assert sim.step_count == 4
    assert tree(store.path) == before
    sim = Simulation(scene(steps=3))
    advance(sim, Output(None, []), progress=lambda p: None)
    assert sim.step_count == 3


def test_a_checkpoint_without_a_writers_state_is_refused_by_name():
    """A checkpoint of the code before the writers (``recorder.*`` keys) cannot be continued:
    the resume says so instead of failing on a missing key."""
    frames = StepInterval(2)
    store = SimpleNamespace()
    output = Output(store, [SeriesWriter(store, frames, [], None, 0.0),
                            ParticleWriter(store, frames)])
    with pytest.raises(ValueError, match="no state of the series writer.*--overwrite"):
        output.load_state({"recorder.schedule": np.zeros(2), "step": np.array([3])})
