"""A sphere settling from rest in a closed container against ten Cate et al. (2002).

ten Cate, Nieuwstad, Derksen & Van den Akker, Phys. Fluids 14, 4012 (2002): a nylon sphere,
d = 15 mm, rho_p = 1120 kg/m3, released from rest with its bottom 120 mm above the floor of a
100 x 100 x 160 mm box of silicone oil. Their Table 1 lists the fluid and u_inf of four cases
(E1-E4); u_inf is the terminal velocity in an unbounded fluid (the drag correlation of Abraham
(1970) gives 0.0383, 0.0599, 0.0906, 0.1284 m/s for E1-E4, the tabulated values to their three
digits). The speed the sphere reaches in the box, u_max, is their Table 2 (u_max / u_inf = 0.947,
0.953, 0.959, 0.955), as transcribed in waLBerla's benchmark of this experiment
(lssfau/walberla, apps/benchmarks/FluidParticleCoupling/SettlingSphereInBox.cpp: 0.035986,
0.05718, 0.087269, 0.12224 m/s). The peak speed of a run is compared with u_max.

Each run stops when the gap to the floor closes to one sphere radius (no contact model) or at
``--t-max``. The script writes a table (markdown, stdout), optionally the traces (``--save``,
one .npz per run) and a PNG of the trajectory and speed. The numerics and the box width can be
varied one at a time (the levers of docs/validation_particles.md):

    NUMBA_NUM_THREADS=2 .venv/bin/python benchmarks/validate_settling.py --case E4 --cells 8 12 \\
        --png docs/validation_settling.png
    NUMBA_NUM_THREADS=2 .venv/bin/python benchmarks/validate_settling.py --cells 8 --retraction 0.5
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np

from pipebed.engine.scene import Scene
from pipebed.engine.simulation import Simulation

D, RHO_P = 15e-3, 1120.0
BOX = (0.1, 0.1, 0.16)
RELEASE = 0.120 + 0.5 * D
CASES = {  # ten Cate et al. (2002): rho_f (kg/m3), mu (Pa s), u_inf (m/s), Re (Table 1),
    # u_max / u_inf measured in the box (Table 2)
    "E1": (970.0, 0.373, 0.038, 1.5, 0.947),
    "E2": (965.0, 0.212, 0.060, 4.1, 0.953),
    "E3": (962.0, 0.113, 0.091, 11.6, 0.959),
    "E4": (960.0, 0.058, 0.128, 31.9, 0.955),
}


def measured_peak(case: str) -> float:
    """u_max of ten Cate et al. (2002), Table 2: the peak speed measured in the box (m/s)."""
    _, _, u_inf, _, ratio = CASES[case]
    return u_inf * ratio


def scene(case: str, numerics: dict[str, Any], width: float = BOX[0]) -> Scene:
    """Case ``case`` of ten Cate et al. with the numerics given (cells, cfl ...), in a box of
    ``width`` x ``width`` x 160 mm (100 mm in the experiment), sphere on the vertical axis."""
    rho_f, mu = CASES[case][:2]
    return Scene.model_validate({
        "name": f"ten_cate_{case}",
        "fluid": {"density": rho_f, "kinematic_viscosity": mu / rho_f},
        "domain": {"kind": "box", "size": [width, width, BOX[2]],
                   "walls": ["x-", "x+", "y-", "y+", "z-", "z+"]},
        "gravity": [0.0, 0.0, -9.81],
        "species": [{"name": "sphere", "diameter": D, "density": RHO_P}],
        "particles": [{"species": "sphere", "position": [0.5 * width, 0.5 * width, RELEASE]}],
        "collisions": {"enabled": False},
        "numerics": numerics,
        "run": {"t_end": 10.0},
    })


def run(case: str, numerics: dict[str, Any], t_max: float, width: float = BOX[0]) -> dict[str, Any]:
    """One settling run; the traces t, z (centre height), w (vertical velocity)."""
    sim = Simulation(scene(case, numerics, width))
    t, z, w = [0.0], [RELEASE], [0.0]
    start = time.perf_counter()
    while sim.t < t_max and sim.particles.position[0, 2] > D:
        sim.step()
        t.append(sim.t)
        z.append(sim.particles.position[0, 2])
        w.append(sim.particles.velocity[0, 2])
    d = sim.derived
    return {"t": np.array(t), "z": np.array(z), "w": np.array(w),
            "wall_s": time.perf_counter() - start, "grid": sim.grid.shape, "steps": sim.step_count,
            "cells": D / d.dx, "markers": int(sim.particle_model.n_markers[0])}


def peak(r: dict[str, Any]) -> tuple[float, float, float]:
    """Peak settling speed, its time and the gap to the floor there (in d)."""
    i = int(np.argmin(r["w"]))
    return float(-r["w"][i]), float(r["t"][i]), float((r["z"][i] - 0.5 * D) / D)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--case", choices=sorted(CASES), default="E4")
    parser.add_argument("--cells", type=float, nargs="+", default=[8, 12])
    parser.add_argument("--t-max", type=float, default=2.0)
    parser.add_argument("--width", type=float, default=BOX[0], help="box width and depth (m)")
    parser.add_argument("--cfl", type=float, help="numerics.cfl (default: the preset's)")
    parser.add_argument("--retraction", type=float, help="numerics.marker_retraction (dx)")
    parser.add_argument("--iterations", type=int, help="numerics.forcing_iterations")
    parser.add_argument("--save", type=Path, help="folder for one .npz of traces per run")
    parser.add_argument("--png", type=Path)
    args = parser.parse_args()
    _, _, u_inf, re, _ = CASES[args.case]
    u_max = measured_peak(args.case)
    extra = {k: v for k, v in (("cfl", args.cfl), ("marker_retraction", args.retraction),
                               ("forcing_iterations", args.iterations)) if v is not None}
    results = {c: run(args.case, {"cells_per_diameter": c, **extra}, args.t_max, args.width)
               for c in args.cells}
    print(f"ten Cate et al. (2002) case {args.case}: Re = {re}, u_inf = {u_inf} m/s (unbounded), "
          f"u_max = {u_max:.4f} m/s (measured in the box); box width {1e3 * args.width:g} mm, "
          f"numerics {extra or 'defaults'}")
    print("| cells per d | grid | markers | steps | peak speed (m/s) | at t (s) | gap (d) "
          "| vs u_max | vs u_inf | wall s |")
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for c, r in results.items():
        top, t_top, gap = peak(r)
        print(f"| {r['cells']:.2f} | {'x'.join(map(str, r['grid']))} | {r['markers']} | "
              f"{r['steps']} | {top:.4f} | {t_top:.3f} | {gap:.2f} | "
              f"{100 * (top / u_max - 1):+.1f} % | {100 * (top / u_inf - 1):+.1f} % | "
              f"{r['wall_s']:.0f} |")
        if args.save:
            args.save.mkdir(parents=True, exist_ok=True)
            np.savez(args.save / f"{args.case}_{c:g}cells.npz", t=r["t"], z=r["z"], w=r["w"])
    if args.png:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(9, 3.6))
        for c, r in results.items():
            ax1.plot(r["t"], (r["z"] - 0.5 * D) * 1e3, label=f"{c:g} cells/d")
            ax2.plot(r["t"], -np.asarray(r["w"]), label=f"{c:g} cells/d")
        ax2.axhline(u_max, color="k", ls="--", lw=1, label="u_max, measured (ten Cate Table 2)")
        ax2.axhline(u_inf, color="0.5", ls=":", lw=1, label="u_inf, unbounded (Table 1)")
        ax1.set(xlabel="t (s)", ylabel="gap to the floor (mm)", title=f"case {args.case}")
        ax2.set(xlabel="t (s)", ylabel="settling speed (m/s)")
        ax2.legend(fontsize=7, loc="lower center")
        fig.tight_layout()
        fig.savefig(args.png, dpi=120)


if __name__ == "__main__":
    main()
