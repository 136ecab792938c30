"""Output writers on schedules, outside the step loop (as Oceananigans' output writers).

Each writer owns one part of the result store (engine/store.py) and a :class:`Schedule`:

    StatisticsWriter  stats/      the averaged cross-section maps (sampled at every frame)
    SeriesWriter      series/     every series of engine/series.py, and their running means
    ParticleWriter    particles/  the particle arrays, and the root's frame coordinates
    FieldWriter       fields/     fluid snapshots
    CheckpointWriter  checkpoint  the restart state (the simulation's and the writers')

A schedule fires on simulated time (:class:`TimeInterval`), on steps (:class:`StepInterval`)
or on wall-clock time (:class:`WallInterval`). Writers that grow one dimension of the store
share one schedule object (the contract: arrays sharing a dimension have the same length).
:class:`Output` holds a run's writers: after each step the loop calls ``write_due`` and the due
writers write, in order, and the store is published once; the loop itself does no I/O.
``Output.for_scene`` builds the writers a scene's ``run`` settings ask for.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

import numpy as np

from .derived import frame_interval
from .series import PARTICLE_ARRAYS, series_values
from .stats import ParticleStatistics

if TYPE_CHECKING:
    from .simulation import Simulation
    from .store import ResultStore

RELATIVE_TOLERANCE = 1e-12
"""A time schedule fires when the simulated time is within this fraction of its next time
(the time steps do not sum exactly to an output time)."""


class Schedule:
    """When a writer is due. ``due`` only asks (several writers may share one schedule);
    ``advance`` moves the schedule past the moment it fired. ``last`` is the run's last step."""

    def due(self, sim: Simulation, last: bool) -> bool:
        raise NotImplementedError

    def advance(self, sim: Simulation) -> None:
        """After the writers that share this schedule have written."""

    def state(self) -> np.ndarray:
        """What a checkpoint keeps of the schedule, to continue bit for bit."""
        return np.zeros(0)

    def load(self, state: np.ndarray) -> None:
        """Restore what ``state`` gave."""


class TimeInterval(Schedule):
    """Every ``interval`` seconds of simulated time, the first at t = 0, and at the last step
    (so the last frame is the state at the end)."""

    def __init__(self, interval: float) -> None:
        self.interval = interval
        self.next_time = 0.0

    def due(self, sim: Simulation, last: bool) -> bool:
        return last or sim.t >= self.next_time * (1.0 - RELATIVE_TOLERANCE)

    def advance(self, sim: Simulation) -> None:
        while self.next_time <= sim.t * (1.0 + RELATIVE_TOLERANCE):
            self.next_time += self.interval

    def state(self) -> np.ndarray:
        return np.array([self.next_time])

    def load(self, state: np.ndarray) -> None:
        self.next_time = float(state[0])


class StepInterval(Schedule):
    """Every ``interval`` steps, the first at step 0, and at the last step."""

    def __init__(self, interval: int) -> None:
        if interval < 1:
            raise ValueError(f"a step interval is at least 1, not {interval}")
        self.interval = interval
        self.next_step = 0

    def due(self, sim: Simulation, last: bool) -> bool:
        return last or sim.step_count >= self.next_step

    def advance(self, sim: Simulation) -> None:
        self.next_step = (sim.step_count // self.interval + 1) * self.interval

    def state(self) -> np.ndarray:
        return np.array([self.next_step])

    def load(self, state: np.ndarray) -> None:
        self.next_step = int(state[0])


class WallInterval(Schedule):
    """Every ``interval`` wall-clock seconds (``clock``), counted from the schedule's creation;
    neither at the start nor, by itself, at the last step. Not kept in a checkpoint: a resumed
    run counts from its own start."""

    def __init__(self, interval: float, clock: Callable[[], float] = time.monotonic) -> None:
        self.interval = interval
        self.clock = clock
        self.last_time = clock()

    def due(self, sim: Simulation, last: bool) -> bool:
        return self.clock() - self.last_time >= self.interval

    def advance(self, sim: Simulation) -> None:
        self.last_time = self.clock()


class Writer:
    """One part of the store, written when its ``schedule`` is due."""

    name = "writer"
    """Its namespace in the checkpoint."""

    def __init__(self, schedule: Schedule, dimension: str | None = None) -> None:
        self.schedule = schedule
        self.dimension = dimension
        """The dimension of the store it grows by one at each write (None: it grows none)."""

    def write(self, sim: Simulation) -> None:
        raise NotImplementedError

    def state_arrays(self) -> dict[str, np.ndarray]:
        """What a checkpoint needs to continue this writer bit for bit (its schedule's state
        included)."""
        return {"schedule": self.schedule.state()}

    def load_state(self, state: Mapping[str, np.ndarray]) -> None:
        self.schedule.load(state["schedule"])


def averaging(sim: Simulation, average_from: float) -> bool:
    """Whether the frame ``sim`` is at enters the averages (from ``run.average_from_t_star``:
    t* with a flow, else t)."""
    return (sim.t_star if sim.scene.flow else sim.t) >= average_from


class StatisticsWriter(Writer):
    """Samples the particle statistics (engine/stats.py) and writes the averaged maps, with
    their averaging window (CF ``cell_methods``, the first and last frame averaged, in s and
    t*). It runs before the series, whose bed height reads the statistics of this frame."""

    name = "stats"

    def __init__(self, store: ResultStore, schedule: Schedule, stats: ParticleStatistics,
                 average_from: float) -> None:
        super().__init__(schedule)
        self.store, self.stats, self.average_from = store, stats, average_from
        self.average_start = np.full(2, np.nan)
        """(t, t*) of the first frame in the averages."""

    def write(self, sim: Simulation) -> None:
        pt = sim.particles
        on = averaging(sim, self.average_from)
        self.stats.sample(pt.position, pt.velocity, pt.radius, pt.species, on)
        if on and np.isnan(self.average_start[0]):
            self.average_start[:] = sim.t, sim.t_star
        if not self.stats.samples:
            return
        window = {"cell_methods": "time: mean x: mean",
                  "averaging_start_time": float(self.average_start[0]),
                  "averaging_end_time": sim.t, "averaging_time_units": "s",
                  "averaging_start_t_star": float(self.average_start[1]),
                  "averaging_end_t_star": sim.t_star, "averaged_frames": self.stats.samples}
        self.store.write_stats({"concentration": self.stats.mean_concentration(),
                                "streamwise_velocity": self.stats.mean_streamwise_velocity()},
                               window, publish=False)

    def state_arrays(self) -> dict[str, np.ndarray]:
        return {**super().state_arrays(), "average_start": self.average_start.copy(),
                **{f"maps.{k}": v for k, v in self.stats.state_arrays().items()}}

    def load_state(self, state: Mapping[str, np.ndarray]) -> None:
        super().load_state(state)
        self.average_start[:] = state["average_start"]
        self.stats.load_state({k.removeprefix("maps."): v for k, v in state.items()
                               if k.startswith("maps.")})


class SeriesWriter(Writer):
    """Every series of the registry (engine/series.py) at a frame, and their means over the
    frames averaged (the run's summary)."""

    name = "series"

    def __init__(self, store: ResultStore, schedule: Schedule, species: list[str],
                 stats: ParticleStatistics | None, average_from: float) -> None:
        super().__init__(schedule, "frame")
        self.store, self.species, self.stats = store, species, stats
        self.average_from = average_from
        self.sums: dict[str, float] = {}
        self.samples = 0

    def write(self, sim: Simulation) -> None:
        values = series_values(sim, self.stats, self.species)
        if averaging(sim, self.average_from):
            for name, value in values.items():
                self.sums[name] = self.sums.get(name, 0.0) + value
            self.samples += 1
        self.store.append("series", "frame", sim.t, sim.t_star, sim.step_count, values)

    def means(self) -> dict[str, float]:
        n = max(self.samples, 1)
        return {k: v / n for k, v in self.sums.items()}

    def state_arrays(self) -> dict[str, np.ndarray]:
        names = sorted(self.sums)
        return {**super().state_arrays(), "samples": np.array([self.samples]),
                "names": np.array(names, dtype=str),
                "sums": np.array([self.sums[k] for k in names])}

    def load_state(self, state: Mapping[str, np.ndarray]) -> None:
        super().load_state(state)
        self.samples = int(state["samples"][0])
        self.sums = dict(zip((str(n) for n in state["names"]),
                             (float(x) for x in state["sums"]), strict=True))


class ParticleWriter(Writer):
    """The particle arrays of a frame (empty ones without particles), then the coordinates of
    the frame at the root: the particle frames are the store's ``frame``."""

    name = "particles"

    def __init__(self, store: ResultStore, schedule: Schedule) -> None:
        super().__init__(schedule, "frame")
        self.store = store

    def write(self, sim: Simulation) -> None:
        pt = sim.particles
        if pt is None:
            arrays = dict.fromkeys(PARTICLE_ARRAYS, np.zeros((0, 3)))
        else:
            arrays = {"position": pt.position, "velocity": pt.velocity,
                      "angular_velocity": pt.angular_velocity,
                      "hydrodynamic_force": sim.particle_model.hydrodynamic_force}
        self.store.append("particles", "frame", sim.t, sim.t_star, sim.step_count, arrays)
        self.store.append("", "frame", sim.t, sim.t_star, sim.step_count, {})


class FieldWriter(Writer):
    """A snapshot of the fluid: u, v, w on their faces, p (in Pa) at the cell centres."""

    name = "fields"

    def __init__(self, store: ResultStore, schedule: Schedule) -> None:
        super().__init__(schedule, "snapshot")
        self.store = store

    def write(self, sim: Simulation) -> None:
        g = sim.grid
        inner = (slice(1, g.shape[0] + 1), slice(1, g.shape[1] + 1), slice(1, g.shape[2] + 1))
        self.store.append("fields", "snapshot", sim.t, sim.t_star, sim.step_count, {
            "u": sim.u[inner], "v": sim.v[inner], "w": sim.w[inner],
            "p": sim.p[inner] * sim.scene.fluid.density})


class WallTime:
    """Wall-clock seconds a run has taken: ``before`` (its earlier calls, from the checkpoint
    resumed) plus this call's since ``start`` on ``clock``."""

    def __init__(self, before: float = 0.0, start: float | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.before, self.clock = before, clock
        self.start = clock() if start is None else start

    def __call__(self) -> float:
        return self.before + self.clock() - self.start


class CheckpointWriter(Writer):
    """The restart checkpoint: the simulation's state and every other writer's (under
    ``output.<writer>.``), with the frame counts to truncate to on resume and the wall-clock
    seconds run so far."""

    name = "checkpoint"

    def __init__(self, store: ResultStore, schedule: Schedule, writers: list[Writer],
                 wall: WallTime) -> None:
        super().__init__(schedule)
        self.store, self.writers, self.wall = store, writers, wall

    def write(self, sim: Simulation) -> None:
        state = dict(sim.state_arrays())
        for writer in self.writers:
            state.update({f"output.{writer.name}.{k}": v
                          for k, v in writer.state_arrays().items()})
        self.store.write_checkpoint(state, {
            "n_frames": self.store.n_frames, "n_snapshots": self.store.n_snapshots,
            "step": sim.step_count, "t": sim.t, "wall_s": self.wall()})


class Output:
    """A run's writers, in the order they write (the checkpoint last), the store they write to
    (None with no writers) and the run's wall time; ``write_due`` is all the loop calls."""

    def __init__(self, store: ResultStore | None, writers: list[Writer],
                 wall: WallTime | None = None) -> None:
        by_dimension: dict[str, Schedule] = {}
        for writer in writers:
            if writer.dimension is None:
                continue
            if by_dimension.setdefault(writer.dimension, writer.schedule) is not writer.schedule:
                raise ValueError(f"the writers of the store's {writer.dimension!r} dimension "
                                 "must share one schedule: its arrays have one length")
        self.checkpointer = next((w for w in writers if isinstance(w, CheckpointWriter)), None)
        if self.checkpointer is not None and writers[-1] is not self.checkpointer:
            raise ValueError("the checkpoint writer comes last: it keeps the others' state")
        self.store, self.writers = store, writers
        self.wall = wall or WallTime()
        self.series = next((w for w in writers if isinstance(w, SeriesWriter)), None)

    @classmethod
    def for_scene(cls, sim: Simulation, store: ResultStore, *,
                  checkpoint_interval: float | None = None,
                  wall: WallTime | None = None) -> Output:
        """The writers a scene's ``run`` asks for: frames (statistics with particles, series,
        particles) every ``output_interval`` of simulated time (default t_end / 200), fluid
        snapshots every ``field_interval`` (none without), and a checkpoint every
        ``checkpoint_interval`` wall-clock seconds (the argument, else the scene's)."""
        run = sim.scene.run
        frames = TimeInterval(frame_interval(run, sim.derived.t_end))
        species = [s.name for s in sim.scene.species]
        writers: list[Writer] = []
        stats = None
        if sim.particles is not None:
            stats = ParticleStatistics.for_simulation(sim)
            writers.append(StatisticsWriter(store, frames, stats, run.average_from_t_star))
        writers += [SeriesWriter(store, frames, species, stats, run.average_from_t_star),
                    ParticleWriter(store, frames)]
        if run.field_interval is not None:
            writers.append(FieldWriter(store, TimeInterval(run.field_interval)))
        wall = wall or WallTime()
        interval = checkpoint_interval or run.checkpoint_interval
        writers.append(CheckpointWriter(store, WallInterval(interval, wall.clock), list(writers),
                                        wall))
        return cls(store, writers, wall)

    def write_due(self, sim: Simulation, last: bool = False) -> None:
        """Each distinct schedule is asked once and, where due, advanced (before any writer
        writes, so that a checkpoint written now continues after this step); the due writers
        write in order, the store is published, and the checkpoint comes last."""
        asked: dict[int, bool] = {}
        for writer in self.writers:
            if id(writer.schedule) not in asked:
                asked[id(writer.schedule)] = writer.schedule.due(sim, last)
        fired = [w for w in self.writers if asked[id(w.schedule)]]
        for schedule in {id(w.schedule): w.schedule for w in fired}.values():
            schedule.advance(sim)
        data = [w for w in fired if w is not self.checkpointer]
        for writer in data:
            writer.write(sim)
        if data:
            self.store.publish()
        if self.checkpointer in fired:
            self.checkpointer.write(sim)

    def checkpoint(self, sim: Simulation) -> None:
        """A checkpoint now, off schedule: at the end, on a stop, a signal or a failure."""
        if self.checkpointer is not None:
            self.checkpointer.write(sim)

    def set_status(self, status: str, **attrs: Any) -> None:
        """The run's status (and e.g. its error or summary) in the store's root attributes."""
        if self.store is not None:
            self.store.set_attrs(status=status, **attrs)

    def means(self) -> dict[str, float]:
        return self.series.means() if self.series is not None else {}

    def averaged_frames(self) -> int:
        return self.series.samples if self.series is not None else 0

    def load_state(self, state: Mapping[str, np.ndarray]) -> None:
        """Restore every writer (but the checkpoint's) from a checkpoint's ``state``."""
        for writer in self.writers:
            if writer is not self.checkpointer:
                prefix = f"output.{writer.name}."
                if f"{prefix}schedule" not in state:
                    raise ValueError(f"the checkpoint holds no state of the {writer.name} "
                                     "writer (written by an older pipebed?): run it again "
                                     "with --overwrite")
                writer.load_state({k.removeprefix(prefix): v for k, v in state.items()
                                   if k.startswith(prefix)})
