"""Running a scene into a store: the step loop with its writers on a schedule.

The loop holds no I/O of its own: output writers are objects on a simulated-time or wall-clock
schedule (frames, field snapshots, checkpoints), and stopping is one ``proceed`` check
(the scene's t_end / t_star_end / steps, a cancellation request, SIGINT or SIGTERM).

SIGINT (Ctrl-C) and SIGTERM only set a flag: the loop sees it at the next step boundary, writes
its checkpoint there and raises KeyboardInterrupt (status "interrupted"), so ``--resume``
continues bit for bit. A second signal stops at once without writing a checkpoint (the store keeps
its last complete one). A process that installed its own handlers (the job worker) keeps them.
"""

from __future__ import annotations

import json
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any

import numpy as np

from pipebed import __version__, storage

from .scene import Scene
from .series import series_meta, series_names, series_values
from .simulation import Simulation, SimulationError
from .stats import ParticleStatistics
from .store import ResultStore, StoreExists, read_attrs


class Cancelled(RuntimeError):
    """The run was asked to stop; its store holds a checkpoint to resume from."""


COMPILING = "compiling"
"""The phase before the first step ends: the simulation is built and the Numba kernels are
compiled (or, once cached, loaded: ``pipebed compile`` fills the cache beforehand)."""
STEPPING = "stepping"


@dataclass(frozen=True)
class Progress:
    step: int
    n_steps: int
    t: float
    t_star: float
    wall_s: float
    eta_s: float | None
    """Wall-clock seconds left, from the rate of the steps after the first (the first step
    carries the compilation); None until two steps have run."""
    fraction: float
    phase: str = STEPPING


class StopSignals:
    """Once installed, SIGINT and SIGTERM record their number in ``signum`` instead of
    interrupting; a second one raises KeyboardInterrupt at once. Installed only in the main
    thread and only over the default handlers; ``restore`` puts those back."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.signum: int | None = None
        self._previous: dict[int, Any] = {}

    def install(self) -> StopSignals:
        if threading.current_thread() is threading.main_thread():
            for sig in self.SIGNALS:
                if signal.getsignal(sig) in (signal.default_int_handler, signal.SIG_DFL):
                    self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        if self.signum is not None:
            raise KeyboardInterrupt(f"second {signal.Signals(signum).name}: stopped mid-step")
        self.signum = signum

    def restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()


class Schedule:
    """Fires every ``interval`` of simulated time (the first time at t = 0)."""

    def __init__(self, interval: float | None) -> None:
        self.interval = interval
        self.next_time = 0.0

    def due(self, t: float, last: bool) -> bool:
        if self.interval is None:
            return False
        if t >= self.next_time * (1.0 - 1e-12) or last:
            while self.next_time <= t * (1.0 + 1e-12):
                self.next_time += self.interval
            return True
        return False


PARTICLE_ARRAYS = ("position", "velocity", "angular_velocity", "hydrodynamic_force")


class Recorder:
    """Frames (particles and series), statistics and field snapshots, on their schedules."""

    def __init__(self, sim: Simulation, store: ResultStore) -> None:
        self.sim, self.store = sim, store
        scene = sim.scene
        t_end = sim.derived.t_end
        self.frames = Schedule(scene.run.output_interval or t_end / 200.0)
        self.fields = Schedule(scene.run.field_interval)
        self.species = [s.name for s in scene.species]
        self.stats = None
        if sim.particles is not None:
            self.stats = ParticleStatistics.for_simulation(sim)
        self.average_from = scene.run.average_from_t_star
        self.average_start = np.full(2, np.nan)
        """(t, t*) of the first frame in the statistics' averages."""
        self.series_sums: dict[str, float] = {}
        self.series_samples = 0

    def averaging(self) -> bool:
        sim = self.sim
        return (sim.t_star if sim.scene.flow else sim.t) >= self.average_from

    def record(self, last: bool = False) -> None:
        sim = self.sim
        if self.frames.due(sim.t, last):
            self._frame()
        if self.fields.due(sim.t, last):
            g = sim.grid
            inner = (slice(1, g.shape[0] + 1), slice(1, g.shape[1] + 1), slice(1, g.shape[2] + 1))
            self.store.append_fields(sim.t, sim.t_star, sim.step_count, {
                "u": sim.u[inner], "v": sim.v[inner], "w": sim.w[inner],
                "p": sim.p[inner] * sim.scene.fluid.density})

    def _frame(self) -> None:
        sim = self.sim
        empty = np.zeros((0, 3))
        particles = dict.fromkeys(PARTICLE_ARRAYS, empty)
        if sim.particles is not None:
            pt = sim.particles
            particles = {"position": pt.position, "velocity": pt.velocity,
                         "angular_velocity": pt.angular_velocity,
                         "hydrodynamic_force": sim.particle_model.hydrodynamic_force}
            self.stats.sample(pt.position, pt.velocity, pt.radius, pt.species, self.averaging())
            if self.averaging() and np.isnan(self.average_start[0]):
                self.average_start[:] = sim.t, sim.t_star
        series = series_values(sim, self.stats, self.species)
        if self.averaging():
            for name, value in series.items():
                self.series_sums[name] = self.series_sums.get(name, 0.0) + value
            self.series_samples += 1
        self.store.append_frame(sim.t, sim.t_star, sim.step_count, particles, series)
        if self.stats is not None and self.stats.samples:
            self._write_stats()

    def _write_stats(self) -> None:
        """The averaged maps, with their averaging window (CF ``cell_methods`` and the first
        and last frame averaged, in s and t*)."""
        sim = self.sim
        window = {"cell_methods": "time: mean x: mean",
                  "averaging_start_time": float(self.average_start[0]),
                  "averaging_end_time": sim.t, "averaging_time_units": "s",
                  "averaging_start_t_star": float(self.average_start[1]),
                  "averaging_end_t_star": sim.t_star, "averaged_frames": self.stats.samples}
        self.store.write_stats({"concentration": self.stats.mean_concentration(),
                                "streamwise_velocity": self.stats.mean_streamwise_velocity()},
                               window)

    def summary(self) -> dict[str, Any]:
        n = max(self.series_samples, 1)
        means = {k: v / n for k, v in self.series_sums.items()}
        sim = self.sim
        out: dict[str, Any] = {"t": sim.t, "t_star": sim.t_star, "steps": sim.step_count,
                               "averaged_frames": self.series_samples, "mean": means}
        if sim.flow is not None and "pressure_gradient" in means:
            scene = sim.scene
            d_h = scene.reference_length
            u_b = scene.flow.bulk_velocity
            if u_b:
                out["darcy_friction_factor"] = (-means["pressure_gradient"] * 2.0 * d_h
                                                / (scene.fluid.density * u_b**2))
        return out

    def state_arrays(self) -> dict[str, np.ndarray]:
        state = {"recorder.schedule": np.array([self.frames.next_time, self.fields.next_time]),
                 "recorder.series_samples": np.array([self.series_samples]),
                 "recorder.average_start": self.average_start.copy()}
        names = sorted(self.series_sums)
        state["recorder.series_sums"] = np.array([self.series_sums[k] for k in names])
        if self.stats is not None:
            for k, v in self.stats.state_arrays().items():
                state[f"recorder.stats.{k}"] = v
        return state

    def load_state(self, state: dict[str, np.ndarray], names: list[str]) -> None:
        self.frames.next_time, self.fields.next_time = (float(x)
                                                        for x in state["recorder.schedule"])
        self.series_samples = int(state["recorder.series_samples"][0])
        self.average_start[:] = state["recorder.average_start"]
        self.series_sums = dict(zip(names, (float(x) for x in state["recorder.series_sums"]),
                                    strict=True))
        if self.stats is not None:
            prefix = "recorder.stats."
            self.stats.load_state({k[len(prefix):]: v for k, v in state.items()
                                   if k.startswith(prefix)})


def _domain_attrs(sim: Simulation) -> dict[str, Any]:
    """The store's ``domain``: the engine's one description of it, with the grid."""
    return {**sim.domain.to_attrs(), "grid": list(sim.grid.shape), "dx": sim.grid.dx}


CONTINUABLE = ("t_end", "t_star_end", "steps", "checkpoint_interval")
"""The ``run`` keys a resumed store may change: a finished (or stopped) run continues to a later
end; every other key is the scene the store was run with."""


def continues(stored: Scene, scene: Scene) -> bool:
    """Whether ``scene`` is ``stored`` with at most the end of the run (``CONTINUABLE``) changed."""
    def fixed(s: Scene) -> dict[str, Any]:
        data = s.model_dump()
        for key in CONTINUABLE:
            data["run"].pop(key, None)
        return data
    return fixed(stored) == fixed(scene)


def run(scene: Scene, out: str | Path | storage.Location, *, resume: bool = False,
        overwrite: bool = False,
        progress: Callable[[Progress], None] | None = None,
        should_stop: Callable[[], bool] | None = None,
        checkpoint_interval: float | None = None, progress_every: int = 10) -> dict[str, Any]:
    """Run ``scene`` into the zarr store ``out`` and return its summary statistics.

    A store that exists is refused unless ``resume`` (continue from its checkpoint, bit for bit)
    or ``overwrite``. Resuming with a later end (``run.t_end``, ``run.t_star_end``,
    ``run.steps``) continues a finished run. A checkpoint is written every
    ``checkpoint_interval`` wall-clock seconds (default: the scene's), at the end, on
    cancellation and on Ctrl-C. ``progress`` hears of the compiling phase (set-up and first step)
    at once, then every ``progress_every`` steps.
    """
    out = storage.location(out)  # a local path or an fsspec URL (pipebed/storage.py)
    start = time.monotonic()
    state: dict[str, np.ndarray] = {}
    meta: dict[str, Any] = {"step": 0, "t": 0.0}
    if resume:
        if not out.exists():
            raise FileNotFoundError(f"{out}: no store to resume")
        store = ResultStore.open(out)
        stored = Scene.model_validate(read_attrs(store.root)["scene"])
        if not continues(stored, scene):
            raise ValueError(f"{out} holds another scene: resume takes the scene it was run "
                             f"with, and may change only run.{', run.'.join(CONTINUABLE)}")
        state, meta = store.read_checkpoint()
    elif out.exists() and not overwrite:
        raise StoreExists(f"{out} exists: pass --resume to continue it or --overwrite "
                          "to replace it")
    wall_before = float(meta.get("wall_s", 0.0))
    if progress is not None:
        progress(_compiling(scene, int(meta["step"]), float(meta["t"]), wall_before))
    sim = Simulation(scene)
    if resume:
        recorder = Recorder(sim, store)
        sim.load_state(state)
        recorder.load_state(state, meta["series_names"])
        store.truncate(meta["n_frames"], meta["n_snapshots"])
        if stored != scene:
            store.set_attrs(scene=json.loads(scene.to_json()), derived=_derived_attrs(sim),
                            status="running")
    else:
        attrs = {"scene": json.loads(scene.to_json()), "code_version": __version__,
                 "models": sim.models, "species": [s.name for s in scene.species],
                 "domain": _domain_attrs(sim), "derived": _derived_attrs(sim)}
        pt = sim.particles
        static = ({"diameter": 2.0 * pt.radius, "species": pt.species} if pt is not None else
                  {"diameter": np.zeros(0), "species": np.zeros(0, dtype=np.int32)})
        species = [s.name for s in scene.species]
        series = {n: series_meta(n, species) for n in series_names(species, pt is not None)}
        store = ResultStore.create(out, attrs, sim.grid, series, species, static,
                                   fields=scene.run.field_interval is not None,
                                   overwrite=overwrite)
        recorder = Recorder(sim, store)
        recorder.record()
    interval = checkpoint_interval or scene.run.checkpoint_interval
    last_checkpoint = time.monotonic()

    def checkpoint() -> None:
        state = {**sim.state_arrays(), **recorder.state_arrays()}
        store.write_checkpoint(state, {
            "n_frames": store.n_frames, "n_snapshots": store.n_snapshots,
            "series_names": sorted(recorder.series_sums), "step": sim.step_count,
            "t": sim.t, "wall_s": wall_before + time.monotonic() - start})

    step0 = sim.step_count
    rate = _StepRate()
    signals = StopSignals().install()
    try:
        while sim.proceed():
            if signals.signum is not None:
                checkpoint()
                raise KeyboardInterrupt(f"{signal.Signals(signals.signum).name} at step "
                                        f"{sim.step_count}")
            if should_stop is not None and should_stop():
                checkpoint()
                store.set_attrs(status="cancelled")
                raise Cancelled(f"cancelled at step {sim.step_count}")
            sim.step()
            recorder.record(last=not sim.proceed())
            now = time.monotonic()
            rate.stepped(now)
            if now - last_checkpoint >= interval:
                checkpoint()
                last_checkpoint = now
            if progress is not None and (sim.step_count % progress_every == 0
                                         or sim.step_count == step0 + 1 or not sim.proceed()):
                progress(_progress(sim, rate, wall_before + now - start))
    except SimulationError as exc:
        checkpoint()
        store.set_attrs(status="failed", error=str(exc))
        raise
    except KeyboardInterrupt:
        # at a step boundary after its checkpoint (a signal), or anywhere (a second signal, or
        # no handler of ours): a mid-step state is never written, the last checkpoint stands
        store.set_attrs(status="interrupted")
        raise
    finally:
        signals.restore()
    if progress is not None:  # also when a resumed run had nothing left to do
        progress(_progress(sim, rate, wall_before + time.monotonic() - start))
    checkpoint()
    summary = recorder.summary()
    summary["wall_s"] = wall_before + time.monotonic() - start
    store.set_attrs(status="finished", summary=summary)
    return summary


class _StepRate:
    """Wall-clock seconds per step, counted from the end of the first step of this call: the
    first step carries the compilation of the kernels, which would swamp the ETA."""

    def __init__(self) -> None:
        self.first: float | None = None
        self.last = 0.0
        self.steps = 0

    def stepped(self, now: float) -> None:
        if self.first is None:
            self.first = now
        else:
            self.steps += 1
        self.last = now

    @property
    def seconds_per_step(self) -> float | None:
        if self.first is None or not self.steps:
            return None
        return (self.last - self.first) / self.steps


def _compiling(scene: Scene, step: int, t: float, wall: float) -> Progress:
    """The report before the simulation exists: at the start, or at the checkpoint resumed."""
    d = scene.derived()
    parts = [step / d.step_limit] if d.step_limit is not None else []
    if d.time_limit is not None:
        parts.append(t / d.time_limit)
    u_b = abs(scene.flow.bulk_velocity) if scene.flow else 0.0
    return Progress(step=step, n_steps=max(d.n_steps, step), t=t,
                    t_star=t * u_b / scene.reference_length if u_b else 0.0, wall_s=wall,
                    eta_s=None, fraction=min(1.0, max(parts, default=0.0)), phase=COMPILING)


def _progress(sim: Simulation, rate: _StepRate, wall: float) -> Progress:
    fraction = sim.fraction_done()
    n_steps = sim.derived.n_steps  # refined from the steps so far once dt has adapted
    if fraction >= 0.02:
        n_steps = max(sim.step_count, round(sim.step_count / fraction))
    per_step = rate.seconds_per_step
    remaining = max(n_steps - sim.step_count, 0)
    eta = 0.0 if remaining == 0 else (None if per_step is None else remaining * per_step)
    return Progress(step=sim.step_count, n_steps=n_steps, t=sim.t, t_star=sim.t_star,
                    wall_s=wall, eta_s=eta, fraction=fraction,
                    phase=STEPPING if rate.first is not None or not sim.proceed() else COMPILING)


def _derived_attrs(sim: Simulation) -> dict[str, Any]:
    return json.loads(json.dumps(sim.derived.as_dict(), default=lambda x: None))


__all__ = ["COMPILING", "CONTINUABLE", "STEPPING", "Cancelled", "Progress", "StoreExists",
           "continues", "run"]
