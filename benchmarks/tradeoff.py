"""The speed-accuracy trade, measured: writes docs/tradeoff.md and docs/img/tradeoff_pareto.png.

    .venv/bin/python benchmarks/tradeoff.py [--window 1.0] [--quick]

For every fidelity preset (draft, standard, paper) it runs the reference problems and records the
error and the cost (wall time on this machine, peak memory of the fields):
- laminar pipe flow (Poiseuille; D = 5 large diameters, so D/dx = 5 x cells per diameter);
- the Stokes array of Zick & Homsy (phi = 0.064, K = 2.810);
- a short window of paper case 3 (t* in [0, --window]): mean streamwise velocity per species and
  bed height, with the `paper` preset as the reference.
Then single knobs around the `draft` preset: cells per diameter, particle sub-steps, time step
(CFL), forcing iterations and markers. Every number comes from a run.
"""

from __future__ import annotations

import argparse
import json
import resource
import time
import tomllib
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from engine.reference import ZICK_HOMSY_K, poiseuille_pipe, stokes_array_drag  # noqa: E402
from engine.scene import PRESETS, Scene, apply_overrides  # noqa: E402
from engine.simulation import Simulation  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SCENES = ROOT.parent / "shared" / "scenes"


def timed(fn, *args, **kwargs) -> tuple[Any, float]:
    t0 = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - t0


def case3_window(overrides: list[str], window: float) -> dict[str, float]:
    data = tomllib.loads((SCENES / "case3.toml").read_text())
    data["numerics"] = {}  # the preset decides, then the knob overrides
    scene = Scene.model_validate(apply_overrides(data, overrides + [f"run.t_star_end={window}"]))
    sim = Simulation(scene)
    t0 = time.perf_counter()
    while sim.proceed():
        sim.step()
    wall = time.perf_counter() - t0
    pt = sim.particles
    out = {"wall_s": wall, "steps": sim.step_count, "cells": sim.grid.n_cells,
           "memory_mb": sim.derived.memory_bytes / 2**20}
    for s, name in enumerate(sp.name for sp in scene.species):
        out[f"u_{name}"] = float(pt.velocity[pt.species == s, 0].mean())
        out[f"z_{name}"] = float(pt.position[pt.species == s, 2].mean())
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--window", type=float, default=1.0, help="case-3 window in t*")
    ap.add_argument("--quick", action="store_true", help="skip the paper preset's case-3 window")
    args = ap.parse_args()
    pipe = Scene.from_file(SCENES / "poiseuille.toml")
    stokes = Scene.from_file(SCENES / "stokes_array.toml")
    rows: list[dict[str, Any]] = []
    for name, preset in PRESETS.items():
        cpd = preset.cells_per_diameter
        p, wall_p = timed(poiseuille_pipe, pipe, 5 * cpd)
        k, wall_k = timed(stokes_array_drag, stokes, cpd,
                          [f"numerics.fidelity=\"{name}\""])
        row = {"preset": name, "cells_per_diameter": cpd, "pipe_error": p.l2_error,
               "pipe_dpdx_error": abs(p.pressure_gradient_ratio - 1.0), "pipe_wall_s": wall_p,
               "stokes_K": k.drag_coefficient,
               "stokes_error": abs(k.drag_coefficient / ZICK_HOMSY_K[0.064] - 1.0),
               "stokes_wall_s": wall_k}
        if not (args.quick and name == "paper"):
            row["case3"] = case3_window([f"numerics.fidelity=\"{name}\""], args.window)
        rows.append(row)
        print(json.dumps(row, default=float), flush=True)
    ref = next((r["case3"] for r in rows if r["preset"] == "paper" and "case3" in r), None)

    knobs: list[tuple[str, str, float, float]] = []
    base = ['numerics.fidelity="draft"']
    for cpd in (6, 8, 10):
        k, wall = timed(stokes_array_drag, stokes, cpd, base)
        knobs.append(("cells per diameter (Stokes K)", str(cpd),
                      abs(k.drag_coefficient / 2.810 - 1), wall))
    for it in (1, 2, 3):
        k, wall = timed(stokes_array_drag, stokes, 8, base + [f"numerics.forcing_iterations={it}"])
        knobs.append(("forcing iterations (Stokes K, 8 cells)", str(it),
                      abs(k.drag_coefficient / 2.810 - 1), wall))
    for m in (100, 180, 400):
        k, wall = timed(stokes_array_drag, stokes, 8, base + [f"numerics.markers={m}"])
        knobs.append(("markers per sphere (Stokes K, 8 cells)", str(m),
                      abs(k.drag_coefficient / 2.810 - 1), wall))
    draft_window = next(r["case3"] for r in rows if r["preset"] == "draft")
    for sub in (10, 20, 50):
        c, _ = timed(case3_window, base + [f"numerics.particle_substeps={sub}"], args.window)
        knobs.append(("particle sub-steps (case 3, u_large vs 50 sub-steps)", str(sub),
                      c["u_large"], c["wall_s"]))
    for cfl in (0.4, 0.8, 1.2):
        c, _ = timed(case3_window, base + [f"numerics.cfl={cfl}"], args.window)
        knobs.append(("CFL (case 3, u_large vs CFL 0.4)", str(cfl), c["u_large"], c["wall_s"]))

    lines = ["# The speed-accuracy trade", "",
             f"Command: `.venv/bin/python benchmarks/tradeoff.py --window {args.window:g}"
             f"{' --quick' if args.quick else ''}` on the 2-core development machine "
             "(shared with other work: wall times are indicative, ratios within a run are what "
             "count). Peak RSS of the whole run: "
             f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB.", "",
             "## Presets", "",
             "| preset | cells/d | sub-steps | CFL | pipe L2 error | pipe dp/dx error | pipe s "
             "| Stokes K | K error | Stokes s | case-3 s | case-3 cells | case-3 memory MiB "
             "| case-3 u_large error | case-3 z_large error (d) |",
             "| " + " | ".join(["---"] * 15) + " |"]
    for r in rows:
        pr = PRESETS[r["preset"]]
        c = r.get("case3")
        u_err = z_err = "n/a"
        if c and ref:
            u_err = f"{abs(c['u_large'] / ref['u_large'] - 1):.3f}"
            z_err = f"{abs(c['z_large'] - ref['z_large']) / 1e-3:.3f}"
        lines.append(
            f"| {r['preset']} | {pr.cells_per_diameter:g} | {pr.particle_substeps} | {pr.cfl} | "
            f"{r['pipe_error']:.2e} | {r['pipe_dpdx_error']:.2e} | {r['pipe_wall_s']:.1f} | "
            f"{r['stokes_K']:.3f} | {r['stokes_error']:.3f} | {r['stokes_wall_s']:.1f} | "
            + (f"{c['wall_s']:.0f} | {c['cells']:,} | {c['memory_mb']:.0f} | " if c else
               "n/a | n/a | n/a | ")
            + f"{u_err} | {z_err} |")
    lines += ["", "The case-3 errors are against the `paper` preset over the same window "
              f"(t* in [0, {args.window:g}], from the same seeded placement).", "",
              "## Single knobs (around `draft`)", "",
              "| knob | value | error or measured value | wall s |", "| --- | --- | --- | --- |"]
    lines += [f"| {k} | {v} | {e:.4g} | {w:.1f} |" for k, v, e, w in knobs]
    lines += ["", f"Draft case-3 window for comparison: u_large = {draft_window['u_large']:.4g} "
              "m/s.", "", "![Pareto](img/tradeoff_pareto.png)", ""]
    fig, ax = plt.subplots(figsize=(6, 4))
    for r in rows:
        ax.loglog(r["stokes_wall_s"], r["stokes_error"], "o", label=f"{r['preset']}: Stokes K")
        ax.loglog(r["pipe_wall_s"], r["pipe_error"], "s", label=f"{r['preset']}: pipe flow")
        c = r.get("case3")
        if c and ref and r["preset"] != "paper":
            ax.loglog(c["wall_s"], max(abs(c["u_large"] / ref["u_large"] - 1), 1e-6), "^",
                      label=f"{r['preset']}: case 3 u_large")
    ax.set_xlabel("wall time (s)")
    ax.set_ylabel("relative error")
    ax.legend(fontsize=7)
    fig.tight_layout()
    (ROOT / "docs" / "img").mkdir(parents=True, exist_ok=True)
    fig.savefig(ROOT / "docs" / "img" / "tradeoff_pareto.png", dpi=110)
    (ROOT / "docs" / "tradeoff.md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
