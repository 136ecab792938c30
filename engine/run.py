"""Running a scene into a store: the step loop, with its writers on schedules.

The loop (``advance``) holds no I/O of its own: it steps the Simulation, then lets the output
writers of engine/writers.py (statistics, series, particle frames, fields, checkpoints, each on a
simulated-time, step or wall-clock schedule) write when due. Stopping is one ``proceed`` check
(the scene's t_end / t_star_end / steps), and at a step boundary a cancellation request, SIGINT
or SIGTERM.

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
from .series import PRESSURE_GRADIENT, series_meta, series_names
from .simulation import Simulation, SimulationError
from .store import ResultStore, StoreExists, read_attrs
from .writers import Output, WallTime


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


def _domain_attrs(sim: Simulation) -> dict[str, Any]:
    """The store's ``domain``: the engine's one description of it, with the grid."""
    return {**sim.domain.to_attrs(), "grid": list(sim.grid.shape), "dx": sim.grid.dx}


CONTINUABLE = ("t_end", "t_star_end", "steps", "checkpoint_interval")
"""The ``run`` keys a resumed store may change: a finished (or stopped) run continues to a later
end; every other key but ``numerics.device`` is the scene the store was run with."""


def continues(stored: Scene, scene: Scene) -> bool:
    """Whether ``scene`` is ``stored`` with at most the end of the run (``CONTINUABLE``) changed."""
    def fixed(s: Scene) -> dict[str, Any]:
        data = s.model_dump()
        for key in CONTINUABLE:
            data["run"].pop(key, None)
        data["numerics"].pop("device", None)  # a checkpoint resumes on either device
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
    store, stored, state, meta = _previous(out, scene, resume, overwrite)
    wall = WallTime(float(meta.get("wall_s", 0.0)), start)
    if progress is not None:
        progress(_compiling(scene, int(meta["step"]), float(meta["t"]), wall.before))
    sim = Simulation(scene)
    if store is None:
        store = _create(sim, out, overwrite)
    output = Output.for_scene(sim, store, checkpoint_interval=checkpoint_interval, wall=wall)
    if resume:
        sim.load_state(state)
        output.load_state(state)
        store.truncate(meta["n_frames"], meta["n_snapshots"])
        if stored != scene:
            store.set_attrs(scene=json.loads(scene.to_json()), derived=_derived_attrs(sim),
                            status="running")
    else:
        output.write_due(sim)
    advance(sim, output, should_stop=should_stop, progress=progress,
            progress_every=progress_every)
    output.checkpoint(sim)
    summary = _summary(sim, output)
    output.set_status("finished", summary=summary)
    return summary


def advance(sim: Simulation, output: Output, *, should_stop: Callable[[], bool] | None = None,
            progress: Callable[[Progress], None] | None = None,
            progress_every: int = 10) -> None:
    """Step ``sim`` while it ``proceed``s, letting ``output``'s writers write when due after
    each step; the loop itself does no I/O. A stop (``should_stop``, SIGINT, SIGTERM) is seen
    at a step boundary: a checkpoint, then Cancelled or KeyboardInterrupt."""
    step0 = sim.step_count
    rate = _StepRate()
    signals = StopSignals().install()
    try:
        while sim.proceed():
            _stop_if_asked(sim, output, signals, should_stop)
            sim.step()
            output.write_due(sim, last=not sim.proceed())
            rate.stepped(time.monotonic())
            if progress is not None and (sim.step_count % progress_every == 0
                                         or sim.step_count == step0 + 1 or not sim.proceed()):
                progress(_progress(sim, rate, output.wall()))
    except SimulationError as exc:
        output.checkpoint(sim)
        output.set_status("failed", error=str(exc))
        raise
    except KeyboardInterrupt:
        # at a step boundary after its checkpoint (a signal), or anywhere (a second signal, or
        # no handler of ours): a mid-step state is never written, the last checkpoint stands
        output.set_status("interrupted")
        raise
    finally:
        signals.restore()
    if progress is not None:  # also when a resumed run had nothing left to do
        progress(_progress(sim, rate, output.wall()))


def _stop_if_asked(sim: Simulation, output: Output, signals: StopSignals,
                   should_stop: Callable[[], bool] | None) -> None:
    """At a step boundary: after a signal, or when ``should_stop`` says so, a checkpoint and
    the exception that ends the run."""
    if signals.signum is not None:
        output.checkpoint(sim)
        raise KeyboardInterrupt(f"{signal.Signals(signals.signum).name} at step "
                                f"{sim.step_count}")
    if should_stop is not None and should_stop():
        output.checkpoint(sim)
        output.set_status("cancelled")
        raise Cancelled(f"cancelled at step {sim.step_count}")


def _previous(out: Path, scene: Scene, resume: bool, overwrite: bool
              ) -> tuple[ResultStore | None, Scene | None, dict[str, np.ndarray], dict[str, Any]]:
    """The store to resume (with the scene it was run with, and its checkpoint's state and
    metadata), or None for a new run, after refusing a store that may not be replaced."""
    if not resume:
        if out.exists() and not overwrite:
            raise StoreExists(f"{out} exists: pass --resume to continue it or --overwrite "
                              "to replace it")
        return None, None, {}, {"step": 0, "t": 0.0}
    if not out.exists():
        raise FileNotFoundError(f"{out}: no store to resume")
    store = ResultStore.open(out)
    stored = Scene.model_validate(read_attrs(store.root)["scene"])
    if not continues(stored, scene):
        raise ValueError(f"{out} holds another scene: resume takes the scene it was run "
                         f"with, and may change only run.{', run.'.join(CONTINUABLE)}")
    state, meta = store.read_checkpoint()
    return store, stored, state, meta


def _create(sim: Simulation, out: Path, overwrite: bool) -> ResultStore:
    """A new store for ``sim``'s scene: its attributes, the series of the registry, the
    particles' static arrays, and the fields' arrays where the scene asks for snapshots."""
    scene = sim.scene
    species = [s.name for s in scene.species]
    attrs = {"scene": json.loads(scene.to_json()), "code_version": __version__,
             "models": sim.models, "species": species,
             "domain": _domain_attrs(sim), "derived": _derived_attrs(sim)}
    pt = sim.particles
    static = ({"diameter": 2.0 * pt.radius, "species": pt.species} if pt is not None else
              {"diameter": np.zeros(0), "species": np.zeros(0, dtype=np.int32)})
    series = {n: series_meta(n, species) for n in series_names(species, pt is not None)}
    return ResultStore.create(out, attrs, sim.grid, series, species, static,
                              fields=scene.run.field_interval is not None, overwrite=overwrite)


def _summary(sim: Simulation, output: Output) -> dict[str, Any]:
    """The run's summary: where it ended, the series' means over the frames averaged, the
    Darcy friction factor of a flow, and the wall time."""
    means = output.means()
    out: dict[str, Any] = {"t": sim.t, "t_star": sim.t_star, "steps": sim.step_count,
                           "averaged_frames": output.averaged_frames(), "mean": means}
    scene = sim.scene
    if sim.flow is not None and PRESSURE_GRADIENT in means and scene.flow.bulk_velocity:
        u_b = scene.flow.bulk_velocity
        out["darcy_friction_factor"] = (-means[PRESSURE_GRADIENT] * 2.0
                                        * scene.reference_length / (scene.fluid.density * u_b**2))
    out["wall_s"] = output.wall()
    return out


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
           "advance", "continues", "run"]
