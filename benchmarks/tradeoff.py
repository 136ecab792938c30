"""The speed-accuracy trade, measured: writes docs/tradeoff.md and docs/img/tradeoff_pareto.png.

    NUMBA_NUM_THREADS=1 .venv/bin/python benchmarks/tradeoff.py [--jobs 2] [--window 1.0]

For every fidelity preset (draft, standard, paper) it runs the reference problems and records the
error and the cost (wall time of the run, peak memory of its process, cells and steps):
- laminar pipe flow (Poiseuille; D = 5 large diameters, so D/dx = 5 x cells per diameter):
  L2 error of the profile and error of the mean pressure gradient against the exact solution;
- the Stokes array of Zick & Homsy (phi = 0.064, K = 2.810);
- a settling sphere: ten Cate et al. (2002) case E4, the peak settling speed against their
  terminal velocity u_inf = 0.128 m/s (benchmarks/validate_settling.py);
- the bouncing sphere: the St = 27 scene in its short box (benchmarks/validate_bounce.py),
  e / e_dry against the experiments' fit exp(-35 / St) and against the `paper` preset;
- a window of paper case 3 (t* in [0, --window]): mean streamwise velocity per species and bed
  height over the second half of the window, against the `paper` preset from the same seeded
  placement.
Then single knobs around `draft`: cells per diameter, forcing iterations and markers (Stokes K),
particle sub-steps (bouncing sphere at St ~ 500, where the contact is fastest), time step (the
CFL number: settling sphere and case-3 window), precision (``numerics.precision`` float64 against
float32: pipe flow at draft's and paper's D/dx, Stokes K, settling sphere, case-3 window; its own
table, ``<!-- table:precision -->``). Last, the stability checks of tests/test_stability.py at a
larger size (``engine.extremes`` at 8 cells per diameter).

Every measurement runs in a fresh process (``--jobs`` at a time) and is kept as JSON under
``--cache``; a second call only reports, unless ``--rerun``. Every number comes from a run.
A case-3 window checkpoints into the cache every ten minutes and continues from there when run
again, so a window longer than one sitting runs in pieces (``--pause-after HOURS`` ends a piece).
A cache of case-3 windows alone (``--only preset/NAME/case3 --window 50``) writes its own table,
``<!-- table:case3_window50 -->``, per preset with the differences from `paper`; each table of the
page is written only from the measurements it shows.
Ctrl-C, or SIGTERM to the command, stops it without losing a window: each running window saves
its checkpoint at the end of its step and pauses, the measurements not yet started do not start,
and one without a checkpoint (minutes long) is dropped on Ctrl-C and run to its end on SIGTERM.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import resource
import signal
import sys
import time
import tomllib
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import validate_bounce  # noqa: E402
import validate_settling  # noqa: E402

from pipebed.engine import extremes  # noqa: E402
from pipebed.engine.reference import ZICK_HOMSY_K, poiseuille_pipe, stokes_array_drag  # noqa: E402
from pipebed.engine.scene import PRESETS, Scene, apply_overrides  # noqa: E402
from pipebed.engine.simulation import Simulation  # noqa: E402
from pipebed.engine.stats import ParticleStatistics  # noqa: E402
from pipebed.engine.warmup import compile_kernels  # noqa: E402

SCENES = ROOT / "scenes"
K_REF = ZICK_HOMSY_K[0.064]
SETTLING_CASE = "E4"
PRECISIONS = ("float64", "float32")
BOUNCE_NU = {"St 27": 1.036e-4, "St 500": 1.0e-5}
"""Viscosities of the bounce cases (m2/s): the scene's own, and the fastest contact."""


def fidelity(name: str) -> list[str]:
    return [f'numerics.fidelity="{name}"']


# ---- the measurements (each returns a flat dict of numbers) -----------------------------------
def pipe(preset: str, precision: str = "float64") -> dict[str, Any]:
    cpd = PRESETS[preset].cells_per_diameter
    r = poiseuille_pipe(Scene.from_file(SCENES / "poiseuille.toml",
                                        [f'numerics.precision="{precision}"']), 5 * cpd)
    return {"error": r.l2_error, "dpdx_error": abs(r.pressure_gradient_ratio - 1.0),
            "steps": r.steps}


def stokes(cells: float, overrides: list[str]) -> dict[str, Any]:
    r = stokes_array_drag(Scene.from_file(SCENES / "stokes_array.toml"), cells, overrides)
    return {"K": r.drag_coefficient, "error": abs(r.drag_coefficient / K_REF - 1.0),
            "steps": r.steps}


def settling(numerics: dict[str, Any]) -> dict[str, Any]:
    r = validate_settling.run(SETTLING_CASE, numerics, t_max=2.0)
    u_inf = validate_settling.CASES[SETTLING_CASE][2]
    top = float(-np.min(r["w"]))
    return {"u_max": top, "error": abs(top / u_inf - 1.0), "steps": r["steps"],
            "cells": int(np.prod(r["grid"]))}


def bounce(nu: float, cells: float, overrides: list[str], cache: Path) -> dict[str, Any]:
    """The short-box bounce of validate_bounce.py, from the St = 27 scene without its own
    numerics (so that the preset, then ``overrides``, decide them)."""
    data = tomllib.loads((SCENES / "bounce_st27.toml").read_text())
    data["numerics"] = {}
    base = cache / "bounce_base.json"
    base.write_text(json.dumps(data))
    ov = validate_bounce.case_overrides(base, nu, cells, "short", 6.0, 3.0, overrides)
    r = validate_bounce.run_case(base, "tradeoff", ov, 12.0, 1.0, "short")
    ratio = r.e / r.e_dry if math.isfinite(r.e) else 0.0
    return {"St": r.stokes, "e_ratio": ratio, "fit": r.fit, "error": abs(ratio - r.fit),
            "steps": r.steps, "cells": int(np.prod(r.grid)),
            "max_overlap": float(max(0.0, -r.min_gap) / (2.0 * r.radius))}


def case3_scene(overrides: list[str], window: float) -> Scene:
    data = tomllib.loads((SCENES / "case3.toml").read_text())
    data["numerics"] = {}  # the preset decides, then the knob overrides
    return Scene.model_validate(apply_overrides(data, overrides + [f"run.t_star_end={window}"]))


class Paused(Exception):
    """A long measurement stopped at its wall-time budget; its checkpoint resumes it."""


MM = 1e3
"""The bed height is measured in m and shown in mm (before: shown in m under an mm label)."""
CHECKPOINT_S = 600.0
"""Wall seconds between the checkpoints of a case-3 window."""


class Stopped(Exception):
    """The command was stopped by Ctrl-C or SIGTERM; its windows continue from their checkpoints."""


_stop: Any = None
"""In a measurement's process: the event that the command was told to stop (``run_all``)."""
_in_window = False
"""In a measurement's process: whether a checkpointed case-3 window is running, which pauses at
the end of its step on the stop; any other measurement is interrupted by Ctrl-C."""


def _listen(stop: Any) -> None:
    """A measurement process's start: Ctrl-C and SIGTERM set ``stop`` (seen by every process
    of the command); outside a checkpointed window, Ctrl-C also interrupts the measurement."""
    global _stop
    _stop = stop

    def handler(signum: int, frame: Any) -> None:
        stop.set()
        if signum == signal.SIGINT and not _in_window:
            raise KeyboardInterrupt

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


def _stopping() -> bool:
    return _stop is not None and _stop.is_set()


def case3(overrides: list[str], window: float, checkpoint: Path | None = None,
          pause_after_s: float | None = None) -> dict[str, Any]:
    """Case 3 from its seeded placement to t* = ``window``; particle means, the bed height and
    the mean pressure gradient (the bed's friction at the fixed flow rate) averaged over every
    fifth step of the window's second half.

    With ``checkpoint``, the state and the running sums are saved there every
    ``CHECKPOINT_S`` of wall time, and a run that finds the file continues from it, bit for
    bit (the `paper` preset's window to t* = 50 takes longer than one session). After
    ``pause_after_s``, or when the command is stopped (``run_all``), the run saves at the end
    of its step and raises ``Paused``. The wall time returned (``wall_before_s`` plus the last
    piece) is that of all the pieces."""
    global _in_window
    scene = case3_scene(overrides, window)
    sim = Simulation(scene)
    stats = ParticleStatistics.for_simulation(sim)
    names = [s.name for s in scene.species]
    sums: dict[str, float] = {}
    samples, wall_before = 0, 0.0
    if checkpoint is not None and checkpoint.exists():
        sums, samples, wall_before = _load_window(sim, checkpoint)
    start = saved = time.perf_counter()
    _in_window = checkpoint is not None
    try:
        while sim.proceed():
            sim.step()
            if sim.t_star >= 0.5 * window and sim.step_count % 5 == 0:
                pt = sim.particles
                stats.sample(pt.position, pt.velocity, pt.radius, pt.species, False)
                now = {"bed_height": stats.bed_height(), "dpdx": sim.pressure_gradient()}
                for s, name in enumerate(names):
                    now[f"u_{name}"] = float(pt.velocity[pt.species == s, 0].mean())
                    now[f"z_{name}"] = float(pt.position[pt.species == s, 2].mean())
                for k, v in now.items():
                    sums[k] = sums.get(k, 0.0) + v
                samples += 1
            if checkpoint is None:
                continue
            clock = time.perf_counter()
            pause = _stopping() or (pause_after_s is not None and clock - start >= pause_after_s)
            if pause or clock - saved >= CHECKPOINT_S:
                _save_window(checkpoint, sim, sums, samples, wall_before + clock - start)
                saved = clock
            if pause:
                raise Paused(f"paused at step {sim.step_count}, t* = {sim.t_star:.3f} of "
                             f"{window:g}; the same command continues from {checkpoint}")
    finally:
        _in_window = False
    out = {k: v / max(samples, 1) for k, v in sums.items()}
    if checkpoint is not None:
        checkpoint.unlink(missing_ok=True)
    return {**out, "steps": sim.step_count, "cells": sim.grid.n_cells, "samples": samples,
            "d_large": max(s.diameter for s in scene.species), "wall_before_s": wall_before}


def _save_window(path: Path, sim: Simulation, sums: dict[str, float], samples: int,
                 wall_s: float) -> None:
    """The simulation's state and the window's sums, written whole or not at all."""
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **{f"sim.{k}": v for k, v in sim.state_arrays().items()},
             **{f"sum.{k}": np.float64(v) for k, v in sums.items()},
             samples=np.int64(samples), wall_s=np.float64(wall_s))
    tmp.replace(path)


def _load_window(sim: Simulation, path: Path) -> tuple[dict[str, float], int, float]:
    with np.load(path) as data:
        sim.load_state({k.removeprefix("sim."): data[k] for k in data.files
                        if k.startswith("sim.")})
        sums = {k.removeprefix("sum."): float(data[k]) for k in data.files
                if k.startswith("sum.")}
        return sums, int(data["samples"]), float(data["wall_s"])


def stability(case: str) -> dict[str, Any]:
    return extremes.measure(case, SCENES, cells=8, steps=200)


# ---- the plan --------------------------------------------------------------------------------
def plan(window: float, cache: Path, pause_after_s: float | None = None
         ) -> dict[str, tuple[Callable[..., dict[str, Any]], tuple]]:
    tasks: dict[str, tuple[Callable[..., dict[str, Any]], tuple]] = {}

    def window_run(key: str, overrides: list[str]) -> None:
        checkpoint = cache / f"{key.replace('/', '__')}__window{window:g}.partial.npz"
        tasks[key] = (case3, (overrides, window, checkpoint, pause_after_s))

    for name, p in PRESETS.items():
        window_run(f"preset/{name}/case3", fidelity(name))
        tasks[f"preset/{name}/settling"] = (settling, ({"fidelity": name},))
        tasks[f"preset/{name}/bounce"] = (bounce, (BOUNCE_NU["St 27"], p.cells_per_diameter,
                                                   fidelity(name), cache))
        tasks[f"preset/{name}/stokes"] = (stokes, (p.cells_per_diameter, fidelity(name)))
        tasks[f"preset/{name}/pipe"] = (pipe, (name,))
    draft = fidelity("draft")
    for cfl in (0.4, 0.8, 1.2):
        window_run(f"knob/cfl/case3/{cfl}", draft + [f"numerics.cfl={cfl}"])
        tasks[f"knob/cfl/settling/{cfl}"] = (settling, ({"fidelity": "draft", "cfl": cfl},))
    for sub in (5, 10, 20, 50):
        tasks[f"knob/substeps/bounce/{sub}"] = (
            bounce, (BOUNCE_NU["St 500"], 8, draft + [f"numerics.particle_substeps={sub}"],
                     cache))
    for cells in (6, 8, 10, 12):
        tasks[f"knob/cells/stokes/{cells}"] = (stokes, (cells, draft))
    for it in (1, 2, 3):
        tasks[f"knob/forcing/stokes/{it}"] = (stokes, (8, draft
                                                        + [f"numerics.forcing_iterations={it}"]))
    for m in (100, 180, 400):
        tasks[f"knob/markers/stokes/{m}"] = (stokes, (8, draft + [f"numerics.markers={m}"]))
    for prec in PRECISIONS:
        knob = [f'numerics.precision="{prec}"']
        tasks[f"knob/precision/pipe/{prec}"] = (pipe, ("draft", prec))
        tasks[f"knob/precision/pipe_paper/{prec}"] = (pipe, ("paper", prec))
        tasks[f"knob/precision/stokes/{prec}"] = (stokes, (8, draft + knob))
        tasks[f"knob/precision/settling/{prec}"] = (settling, ({"fidelity": "draft",
                                                                "precision": prec},))
        window_run(f"knob/precision/case3/{prec}", draft + knob)
    for case in extremes.CASES:
        tasks[f"stability/{case}"] = (stability, (case,))
    return tasks


def peak_rss_mib() -> float:
    """The peak resident memory of this process, MiB: Linux's ``VmHWM``, which counts only the
    process's own address space. (``ru_maxrss`` does not: a spawned child starts from the peak of
    the parent it was forked from, and the parent here holds every compiled kernel, 0.7-1.1 GiB,
    so every measurement showed at least that.) Where there is no /proc, ``ru_maxrss`` (KiB,
    bytes on macOS)."""
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 1024


def measure(key: str, fn: Callable[..., dict[str, Any]], args: tuple, cache: Path) -> str:
    """Runs one measurement in this (fresh) process and writes it to the cache; a paused one
    leaves only its checkpoint."""
    if _stopping():
        return f"{key}: not started (stopped)"
    base = peak_rss_mib()
    t0 = time.perf_counter()
    try:
        out = fn(*args)
    except Paused as paused:
        return f"{key}: {paused}"
    except KeyboardInterrupt:
        return f"{key}: stopped, not saved"
    out["wall_s"] = out.pop("wall_before_s", 0.0) + time.perf_counter() - t0
    out["peak_rss_mib"] = peak_rss_mib()
    out["run_rss_mib"] = out["peak_rss_mib"] - base
    path = cache / (key.replace("/", "__") + ".json")
    path.write_text(json.dumps(out, default=float))
    return f"{key}: {json.dumps(out, default=float)}"


def run_all(items: list[tuple[str, Callable[..., dict[str, Any]], tuple, Path]],
            jobs: int) -> Iterator[str]:
    """Each measurement (key, function, arguments, cache) in a fresh spawned process, ``jobs``
    at a time; yields each one's line as it ends. Ctrl-C or SIGTERM to this process (or Ctrl-C
    to the measurements') stops the command: the running windows pause at the end of their
    step, the measurements not yet started are dropped, and ``Stopped`` is raised after the
    last running one has ended."""
    ctx = multiprocessing.get_context("spawn")
    stop = ctx.Event()
    previous = {s: signal.signal(s, lambda signum, frame: stop.set())
                for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        with ProcessPoolExecutor(jobs, mp_context=ctx, initializer=_listen, initargs=(stop,),
                                 max_tasks_per_child=1) as pool:
            futures = [pool.submit(measure, *item) for item in items]
            for future in as_completed(futures):
                if stop.is_set():
                    for waiting in futures:
                        waiting.cancel()
                if not future.cancelled():
                    yield future.result()
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    if stop.is_set():
        raise Stopped("stopped: the same command continues the paused windows from their "
                      "checkpoints")


def warm_up() -> None:
    """Compiles (or loads from the cache) every kernel before anything is timed: the engine's
    warm-up scenes in both precisions, the Stokes array, and the two-cell pipe of ``pipe``
    (transforms along all three axes) for a few steps in each precision."""
    compile_kernels()
    stokes(5, fidelity("draft"))
    for prec in PRECISIONS:
        base = Scene.from_file(SCENES / "poiseuille.toml", [f'numerics.precision="{prec}"',
                                                            "domain.length=2.5e-4"])
        Simulation(base).run_steps(2)


# ---- the report ------------------------------------------------------------------------------
def report(done: dict[str, dict[str, Any]], command: str, window: float) -> str:
    def get(key: str) -> dict[str, Any] | None:
        return done.get(key)

    def cell(key: str, fmt: str, field: str = "error", scale: float = 1.0) -> str:
        r = get(key)
        if r is None or field not in r:
            return "n/a"
        return format(r[field] if scale == 1.0 else r[field] * scale, fmt)

    ref3, ref_b = get("preset/paper/case3"), get("preset/paper/bounce")
    lines = [f"Command: `{command}` on the 2-core development machine, every measurement in a "
             "fresh process with one thread (wall times are of the runs alone; peak memory is "
             "the process's, interpreter and compiled kernels included, about 200 MiB).", "",
             "## Presets", "",
             "What each preset fixes (explicit scene keys override it):", "",
             "| preset | cells/d | CFL | particle sub-steps | forcing iterations "
             "| marker retraction |", "| --- | ---: | ---: | ---: | ---: | ---: |"]
    for name, p in PRESETS.items():
        lines.append(f"| {name} | {p.cells_per_diameter:g} | {p.cfl} | {p.particle_substeps} "
                     f"| {p.forcing_iterations} | {p.marker_retraction} |")
    lines += ["", "Error and cost on the reference problems:", "",
              "| problem | measure | " + " | ".join(PRESETS) + " |",
              "| --- | --- | " + " | ".join(["---:"] * len(PRESETS)) + " |"]

    def row(problem: str, measure: str, fmt: str, field: str, scale: float = 1.0) -> None:
        vals = [cell(f"preset/{n}/{problem}", fmt, field, scale) for n in PRESETS]
        lines.append(f"| {problem} | {measure} | " + " | ".join(vals) + " |")

    row("pipe", "L2 error of u(r)", ".2e", "error")
    row("pipe", "error of -dp/dx", ".2e", "dpdx_error")
    row("pipe", "wall s", ".1f", "wall_s")
    row("stokes", "K (Zick & Homsy 2.810)", ".3f", "K")
    row("stokes", "error of K", ".3f", "error")
    row("stokes", "wall s", ".1f", "wall_s")
    row("stokes", "peak memory MiB", ".0f", "peak_rss_mib")
    row("settling", "peak speed m/s (u_inf 0.128)", ".4f", "u_max")
    row("settling", "error against u_inf", ".3f", "error")
    row("settling", "wall s", ".0f", "wall_s")
    row("settling", "peak memory MiB", ".0f", "peak_rss_mib")
    row("bounce", "St of the impact", ".1f", "St")
    row("bounce", "e / e_dry (fit exp(-35/St))", ".3f", "e_ratio")
    row("bounce", "error against the fit", ".3f", "error")
    if ref_b:
        vals = [cell(f"preset/{n}/bounce", ".3f", "e_ratio") for n in PRESETS]
        diffs = [f"{abs(float(v) - ref_b['e_ratio']):.3f}" if v != "n/a" else v for v in vals]
        lines.append("| bounce | e / e_dry against `paper` | " + " | ".join(diffs) + " |")
    row("bounce", "max overlap / d", ".3f", "max_overlap")
    row("bounce", "wall s", ".0f", "wall_s")
    row("case3", "cells", ",", "cells")
    row("case3", "steps", "d", "steps")
    for name in ("large", "small"):
        row("case3", f"u_{name} m/s", ".4f", f"u_{name}")
    row("case3", "bed height mm", ".2f", "bed_height", MM)
    row("case3", "dp/dx Pa/m", ".2f", "dpdx")
    if ref3:
        def against_paper(label: str, field: str, error: Callable[[dict[str, Any]], float]
                          ) -> None:
            vals = [f"{error(r):.3f}" if (r := get(f"preset/{n}/case3")) and field in r
                    and field in ref3 else "n/a" for n in PRESETS]
            lines.append(f"| case3 | {label} against `paper` | " + " | ".join(vals) + " |")

        for name in ("large", "small"):
            against_paper(f"u_{name} error", f"u_{name}",
                          lambda r, k=f"u_{name}": abs(r[k] / ref3[k] - 1.0))
        against_paper("bed height error (large d)", "bed_height",
                      lambda r: abs(r["bed_height"] - ref3["bed_height"]) / r["d_large"])
        against_paper("dp/dx error", "dpdx", lambda r: abs(r["dpdx"] / ref3["dpdx"] - 1.0))
    row("case3", "wall s", ".0f", "wall_s")
    row("case3", "peak memory MiB", ".0f", "peak_rss_mib")
    estimates = {n: case3_scene(fidelity(n), window).derived() for n in PRESETS}
    est_wall = [f"{estimates[n].estimated_wall_s / estimates[n].n_steps * r['steps']:.0f}"
                if (r := get(f"preset/{n}/case3")) else "n/a" for n in PRESETS]
    lines.append("| case3 | `pipebed check` wall s estimate for the steps taken | "
                 + " | ".join(est_wall) + " |")
    est_mem = [f"{estimates[n].memory_bytes / 2**20:.0f}" for n in PRESETS]
    lines.append("| case3 | `pipebed check` memory estimate MiB (fields, markers, particles) | "
                 + " | ".join(est_mem) + " |")
    row("case3", "measured memory of the run MiB (peak RSS less the start)", ".0f",
        "run_rss_mib")
    lines += ["", f"Case 3 runs from the seeded placement to t* = {window:g}; the particle means "
              f"and the bed height (mm; instantaneous maps) are averaged over t* in "
              f"[{window / 2:g}, {window:g}].", "",
              "![Pareto: error against wall time](img/tradeoff_pareto.png)", "",
              "## Single knobs (around `draft`)", "",
              "| knob | problem | value | measured | error | wall s |",
              "| --- | --- | ---: | ---: | ---: | ---: |"]

    def knob(label: str, prefix: str, values: tuple, measured: str, fmt: str,
             error: Callable[[dict[str, Any]], float] | None = None) -> None:
        for v in values:
            r = get(f"{prefix}/{v}")
            if r is None:
                continue
            err = error(r) if error else r["error"]
            lines.append(f"| {label} | {prefix.split('/')[2]} | {v} | {r[measured]:{fmt}} | "
                         f"{err:.3g} | {r['wall_s']:.1f} |")

    knob("cells per diameter", "knob/cells/stokes", (6, 8, 10, 12), "K", ".4f")
    knob("forcing iterations", "knob/forcing/stokes", (1, 2, 3), "K", ".4f")
    knob("markers per sphere", "knob/markers/stokes", (100, 180, 400), "K", ".4f")
    sub_ref = get("knob/substeps/bounce/50")
    knob("particle sub-steps (error: e against 50)", "knob/substeps/bounce", (5, 10, 20, 50),
         "e_ratio", ".4f",
         (lambda r: abs(r["e_ratio"] - sub_ref["e_ratio"])) if sub_ref else None)
    knob("CFL (error: against u_inf)", "knob/cfl/settling", (0.4, 0.8, 1.2), "u_max", ".4f")
    cfl_ref = get("knob/cfl/case3/0.4")
    knob("CFL (error: u_large against CFL 0.4)", "knob/cfl/case3", (0.4, 0.8, 1.2), "u_large",
         ".4f", (lambda r: abs(r["u_large"] / cfl_ref["u_large"] - 1)) if cfl_ref else None)
    lines += ["", "The Stokes array is steady: its knobs change the converged drag only. "
              "Sub-steps are measured on the bounce at St ~ 500 (the fastest contact; e / e_dry "
              "shown), where the contact's N dt is resolved by the sub-steps alone.", "",
              "## Stability at a larger size", "",
              "The checks of `tests/test_stability.py` at 8 cells per diameter and 200 steps "
              "(`engine/extremes.py`): either the scene is refused up front, with the message "
              "shown, or it runs and the table gives what was measured over the run.", "",
              "| case | outcome | flow rate error | max speed / velocity scale | max overlap / d "
              "| max centre distance / R | wall s |",
              "| --- | --- | ---: | ---: | ---: | ---: | ---: |"]
    for case in extremes.CASES:
        r = get(f"stability/{case}")
        if r is None:
            continue
        if r["refused"]:
            lines.append(f"| {case} | refused: {r['message']} | | | | | {r['wall_s']:.1f} |")
        else:
            verdict = "; ".join(r["problems"]) if r["problems"] else "sound"
            flow = r["flow_rate_error"]
            lines.append(f"| {case} | ran {r['steps']} steps: {verdict} | "
                         + ("no flow | " if math.isnan(flow) else f"{flow:.1e} | ")
                         + f"{r['max_speed_ratio']:.2f} | {r['max_overlap']:.3f} | "
                         f"{r['max_reach']:.3f} | {r['wall_s']:.0f} |")
    return "\n".join(lines) + "\n"


def precision_report(done: dict[str, dict[str, Any]], window: float) -> str:
    """The precision knob around `draft`: each problem in float64 and float32, the float32 value's
    difference from float64's beside the problem's own error, and the wall times."""
    lines = ["Around `draft` (one thread, each run in a fresh process): `numerics.precision` "
             "float64 against float32.", "",
             "| problem | measure | float64 | float32 | float32 - float64 | wall s float64 "
             "| wall s float32 | float32 / float64 wall |",
             "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
    rows = [("pipe", "draft D/dx 40: L2 error of u(r)", "error", ".3e"),
            ("pipe", "draft D/dx 40: error of -dp/dx", "dpdx_error", ".3e"),
            ("pipe_paper", "paper D/dx 80: L2 error of u(r)", "error", ".3e"),
            ("pipe_paper", "paper D/dx 80: error of -dp/dx", "dpdx_error", ".3e"),
            ("stokes", "K (Zick & Homsy 2.810)", "K", ".5f"),
            ("settling", "peak speed m/s (u_inf 0.128)", "u_max", ".5f"),
            ("case3", "u_large m/s (window's second half)", "u_large", ".5f"),
            ("case3", "u_small m/s (window's second half)", "u_small", ".5f"),
            ("case3", "bed height mm", "bed_height", ".4f")]
    for problem, label, field, fmt in rows:
        a, b = (done.get(f"knob/precision/{problem}/{p}") for p in PRECISIONS)
        if a is None or b is None:
            continue
        scale = MM if field == "bed_height" else 1.0
        va, vb = a[field] * scale, b[field] * scale
        lines.append(f"| {problem} | {label} | {va:{fmt}} | {vb:{fmt}} | "
                     f"{vb - va:+.2e} | {a['wall_s']:.1f} | {b['wall_s']:.1f} | "
                     f"{b['wall_s'] / a['wall_s']:.2f} |")
    est = [case3_scene(fidelity("draft") + [f'numerics.precision="{p}"'], window).derived()
           for p in PRECISIONS]
    lines.append(f"| case3 | `pipebed check` memory estimate MiB | "
                 f"{est[0].memory_bytes / 2**20:.0f} | {est[1].memory_bytes / 2**20:.0f} | "
                 "| | | |")
    return "\n".join(lines) + "\n"


def window_report(done: dict[str, dict[str, Any]], window: float) -> str:
    """A cache of case-3 windows alone (the long window, run on its own): per preset the means
    over t* in [window / 2, window], each with its error against `paper`, and the cost."""
    ref = done.get("preset/paper/case3")

    def error(r: dict[str, Any], field: str) -> str:
        if ref is None or r is ref:
            return ""
        if field == "bed_height":
            return f" ({(r[field] - ref[field]) / r['d_large']:+.2f} d)"
        return f" ({100.0 * (r[field] / ref[field] - 1.0):+.1f} %)"

    lines = [f"Case 3 from its seeded placement to t* = {window:g}, means over t* "
             f"{window / 2:g}-{window:g} (every fifth step); in brackets the difference from "
             "`paper` (relative, and for the bed height in large diameters d). The wall time "
             "is that of all the window's pieces.", "",
             "| preset | cells | steps | cells x steps | u_large m/s | u_small m/s "
             "| bed height mm | dp/dx Pa/m | wall s |",
             "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for name in PRESETS:
        r = done.get(f"preset/{name}/case3")
        if r is None:
            lines.append(f"| {name} | not run | | | | | | | |")
            continue
        lines.append(f"| {name} | {r['cells']:,} | {r['steps']:,} | "
                     f"{r['cells'] * r['steps']:.2e} | {r['u_large']:.4f}{error(r, 'u_large')} | "
                     f"{r['u_small']:.4f}{error(r, 'u_small')} | "
                     f"{r['bed_height'] * MM:.2f}{error(r, 'bed_height')} | "
                     f"{r['dpdx']:.1f}{error(r, 'dpdx')} | {r['wall_s']:.0f} |")
    return "\n".join(lines) + "\n"


def pareto(done: dict[str, dict[str, Any]], png: Path) -> None:
    fig, ax = plt.subplots(figsize=(8.5, 4.2))
    problems = {"pipe": ("s", "pipe flow (L2)"), "stokes": ("o", "Stokes array (K)"),
                "settling": ("v", "settling sphere (u_inf)"),
                "bounce": ("D", "bouncing sphere (e vs fit)")}
    colours = dict(zip(PRESETS, ("tab:orange", "tab:blue", "tab:green"), strict=True))
    for problem, (marker, label) in problems.items():
        pts = [(done[k]["wall_s"], max(done[k]["error"], 1e-6), n) for n in PRESETS
               if (k := f"preset/{n}/{problem}") in done]
        if pts:
            ax.loglog([p[0] for p in pts], [p[1] for p in pts], "-", color="0.7", lw=0.8)
            for w, e, n in pts:
                ax.loglog(w, e, marker, color=colours[n])
            ax.plot([], [], marker, color="0.3", label=label)
    ref = done.get("preset/paper/case3")
    if ref:
        pts = [(done[k]["wall_s"], abs(done[k]["u_large"] / ref["u_large"] - 1), n)
               for n in PRESETS if n != "paper" and (k := f"preset/{n}/case3") in done]
        for w, e, n in pts:
            ax.loglog(w, max(e, 1e-6), "^", color=colours[n])
        ax.plot([], [], "^", color="0.3", label="case 3 u_large (vs paper)")
    for n, c in colours.items():
        ax.plot([], [], "s", color=c, label=n)
    ax.set_xlabel("wall time of the run (s, one thread)")
    ax.set_ylabel("error")
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.02, 0.5))
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)


DOC_STUB = """# The speed-accuracy trade

Generated by `benchmarks/tradeoff.py` between the markers; the reading below them is written by
hand.

<!-- table:report -->
<!-- /table:report -->

## Precision (around `draft`)

<!-- table:precision -->
<!-- /table:precision -->
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--window", type=float, default=1.0, help="case-3 window in t*")
    ap.add_argument("--jobs", type=int, default=1, help="measurements run at once")
    ap.add_argument("--only", default="", help="run only the keys starting with this")
    ap.add_argument("--cache", type=Path, default=ROOT / "runs" / "tradeoff")
    ap.add_argument("--rerun", action="store_true", help="run again what the cache holds")
    ap.add_argument("--pause-after", type=float, default=None, metavar="HOURS",
                    help="case-3 windows save a checkpoint and stop after this wall time; the "
                         "same command continues them")
    ap.add_argument("--md", type=Path, default=ROOT / "docs" / "tradeoff.md")
    ap.add_argument("--png", type=Path, default=ROOT / "docs" / "img" / "tradeoff_pareto.png")
    args = ap.parse_args()
    args.cache.mkdir(parents=True, exist_ok=True)
    tasks = plan(args.window, args.cache,
                 None if args.pause_after is None else 3600.0 * args.pause_after)
    todo = [(k, fn, a) for k, (fn, a) in tasks.items() if k.startswith(args.only)
            and (args.rerun or not (args.cache / (k.replace("/", "__") + ".json")).exists())]
    if args.rerun:  # from the start, not from the checkpoint of an unfinished window
        for _, fn, a in todo:
            if fn is case3 and a[2] is not None:
                a[2].unlink(missing_ok=True)
    # the longest first, so that two jobs finish together
    todo.sort(key=lambda t: ("paper" not in t[0], "standard" not in t[0],
                             not any(p in t[0] for p in ("case3", "settling"))))
    if todo:
        warm_up()
        try:
            for line in run_all([(k, fn, a, args.cache) for k, fn, a in todo], args.jobs):
                print(line, flush=True)
        except Stopped as stopped:
            sys.exit(str(stopped))
    done = {k: json.loads(p.read_text()) for k in tasks
            if (p := args.cache / (k.replace("/", "__") + ".json")).exists()}
    command = ("NUMBA_NUM_THREADS=1 .venv/bin/python benchmarks/tradeoff.py "
               f"--window {args.window:g}")
    # each table from the measurements it shows; the page keeps the others as they are
    tables = {}
    if any(k.startswith("knob/precision/") for k in done):
        tables["precision"] = precision_report(done, window=args.window)
    if any(k.startswith("preset/") and not k.endswith("/case3") for k in done):
        tables["report"] = report(done, command, args.window)
        pareto(done, args.png)
    elif any(k.startswith("preset/") for k in done):
        tables[f"case3_window{args.window:g}"] = window_report(done, args.window)
    validate_bounce.write_doc(args.md, tables, DOC_STUB)
    print("\n\n".join(tables.values()))


if __name__ == "__main__":
    main()
