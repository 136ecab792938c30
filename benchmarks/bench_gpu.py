"""The checks of issue 16 on one device: the pipe-order check, the Stokes-array K, and the cost of
paper case 3 by part of the step.

    python benchmarks/bench_gpu.py pipe-order [--device cuda]
    python benchmarks/bench_gpu.py stokes [--device cuda] [--cells 16]
    python benchmarks/bench_gpu.py case3 [--device cuda] [--cells 16] [--steps 200]
                                         [--fluid-only] [--set KEY=VALUE ...]

pipe-order: steady laminar pipe flow from a plug at D/dx = 20, 30, 40 (engine/reference.py,
as tests/test_fluid.py): the fitted order of the L2 error (>= 1.5), dp/dx against
32 mu U_b / D^2, the flow rate. stokes: K = F / (6 pi mu a U) of the fixed sphere of
scenes/stokes_array.toml against Zick & Homsy's 2.810. case3: scenes/case3.toml at ``--cells``
per large diameter, one step to compile, then ``--steps`` timed steps: ns per cell per step by
part (``Simulation.timers``, each part timed after a device synchronisation) and the wall time
this gives for the scene's t* = 300. ``--fluid-only`` drops the spheres (a device that cannot
run them yet is told so and falls back to that). Runs on the CPU, the GPU, or Numba's CUDA
simulator (NUMBA_ENABLE_CUDASIM=1) at a tiny size, e.g.

    NUMBA_ENABLE_CUDASIM=1 python benchmarks/bench_gpu.py case3 --device cuda --fluid-only \
        --cells 4 --steps 2 --set domain.length=1e-3

``--json PATH`` also writes the figures as JSON.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from pipebed.engine.reference import fitted_order, poiseuille_pipe, stokes_array_drag
from pipebed.engine.scene import Scene, apply_overrides, format_errors, parse_text
from pipebed.engine.simulation import Simulation

SCENES = Path(__file__).resolve().parents[1] / "scenes"
K_ZICK_HOMSY = 2.810


def with_device(data: dict[str, Any], device: str) -> dict[str, Any]:
    return {**data, "numerics": {**data.get("numerics", {}), "device": device}}


def pipe_order(device: str) -> dict[str, Any]:
    base = Scene.model_validate(with_device(
        parse_text((SCENES / "poiseuille.toml").read_text(), "toml"), device))
    runs = []
    for cells in (20, 30, 40):
        start = time.perf_counter()
        r = poiseuille_pipe(base, cells)
        runs.append(r)
        print(f"  D/dx = {cells}: L2 {r.l2_error:.3e}, dp/dx ratio "
              f"{r.pressure_gradient_ratio:.4f}, flow rate {r.flow_rate_error:+.1e}, "
              f"{r.steps} steps, {time.perf_counter() - start:.1f} s", flush=True)
    order = fitted_order([1.0 / r.cells_per_diameter for r in runs], [r.l2_error for r in runs])
    finest = runs[-1]
    ok = (order >= 1.5 and abs(finest.pressure_gradient_ratio - 1.0) < 0.02
          and abs(finest.flow_rate_error) < 1e-10)
    print(f"pipe order {order:.2f} (>= 1.5), dp/dx ratio {finest.pressure_gradient_ratio:.4f} "
          f"(within 2 %), flow rate {finest.flow_rate_error:+.1e}: {'pass' if ok else 'FAIL'}")
    return {"order": order, "pressure_gradient_ratio": finest.pressure_gradient_ratio,
            "flow_rate_error": finest.flow_rate_error, "pass": ok}


def stokes(device: str, cells: float) -> dict[str, Any]:
    data = with_device(parse_text((SCENES / "stokes_array.toml").read_text(), "toml"), device)
    try:
        base = Scene.model_validate(data)
    except ValidationError as exc:
        print("stokes: refused:", "; ".join(format_errors(exc)))
        return {"refused": format_errors(exc)}
    start = time.perf_counter()
    r = stokes_array_drag(base, cells, ["run.t_end=1.0"])
    error = r.drag_coefficient / K_ZICK_HOMSY - 1.0
    print(f"stokes array at {cells:g} cells: K = {r.drag_coefficient:.4f} ({error:+.2%} against "
          f"{K_ZICK_HOMSY}), {r.steps} steps, {time.perf_counter() - start:.1f} s")
    return {"k": r.drag_coefficient, "error": error, "steps": r.steps}


def case3(device: str, cells: float, steps: int, fluid_only: bool,
          overrides: list[str]) -> dict[str, Any]:
    data = parse_text((SCENES / "case3.toml").read_text(), "toml")
    data["numerics"] = {**data["numerics"], "cells_per_diameter": cells}
    data = apply_overrides(with_device(data, device), overrides)
    t_star_end = float(data["run"]["t_star_end"])
    data["run"] = {k: v for k, v in data["run"].items() if k != "t_star_end"} | {
        "steps": steps + 1}
    if fluid_only:
        data = {k: v for k, v in data.items() if k not in ("species", "particles")}
    try:
        scene = Scene.model_validate(data)
    except ValidationError as exc:
        errors = [e for e in format_errors(exc) if e.startswith("numerics.device")]
        if fluid_only or not errors:
            raise
        print("case3: the spheres refused on this device (" + "; ".join(errors)
              + "): fluid only")
        return case3(device, cells, steps, True, overrides)
    start = time.perf_counter()
    sim = Simulation(scene)
    setup = time.perf_counter() - start
    start = time.perf_counter()
    sim.step()
    first = time.perf_counter() - start
    sim.timers.clear()
    start = time.perf_counter()
    sim.run_steps(steps)
    wall = time.perf_counter() - start
    n = sim.grid.n_cells
    per_step = wall / steps
    u_b, d = scene.flow.bulk_velocity, scene.reference_length
    steps_needed = t_star_end * d / u_b / sim.dt
    parts = {k: v / (n * steps) * 1e9 for k, v in sim.timers.items()}
    label = "fluid only" if fluid_only else f"{len(sim.particles or [])} spheres"
    print(f"case3 on {device} ({label}), grid {sim.grid.shape} = {n} cells, {cells:g} cells "
          f"per large diameter: set-up {setup:.1f} s, first step (compiling) {first:.1f} s, "
          f"{steps} steps {wall:.2f} s = {per_step * 1e3:.2f} ms a step, "
          f"{per_step / n * 1e9:.2f} ns/cell/step")
    for part, ns in parts.items():
        print(f"  {part:22s} {ns:8.2f} ns/cell/step")
    print(f"  t* = {t_star_end:g} at dt = {sim.dt:.4e} s: {steps_needed:.0f} steps, about "
          f"{steps_needed * per_step / 60.0:.1f} min")
    if not all(math.isfinite(getattr(sim, f).max()) for f in ("u", "v", "w")):
        raise RuntimeError("case3: non-finite fields")
    return {"device": device, "grid": list(sim.grid.shape), "cells": n, "steps": steps,
            "fluid_only": fluid_only, "ms_per_step": per_step * 1e3,
            "ns_per_cell_step": per_step / n * 1e9, "parts_ns_per_cell_step": parts,
            "t_star_end": t_star_end, "estimate_min": steps_needed * per_step / 60.0,
            "first_step_s": first, "setup_s": setup}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("check", choices=["pipe-order", "stokes", "case3"])
    ap.add_argument("--device", choices=["cpu", "cuda"], default="cuda")
    ap.add_argument("--cells", type=float, default=16.0)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--fluid-only", action="store_true")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    if args.check == "pipe-order":
        out = pipe_order(args.device)
    elif args.check == "stokes":
        out = stokes(args.device, args.cells)
    else:
        out = case3(args.device, args.cells, args.steps, args.fluid_only, args.set)
    if args.json is not None:
        args.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
