"""A sphere settling from rest in a closed container against ten Cate et al. (2002).

ten Cate, Nieuwstad, Derksen & Van den Akker, Phys. Fluids 14, 4012 (2002): a nylon sphere,
d = 15 mm, rho_p = 1120 kg/m3, released from rest with its bottom 120 mm above the floor of a
100 x 100 x 160 mm box of silicone oil. Their Table 1 lists the fluid and the measured terminal
velocity u_inf of four cases (E1-E4). This script runs one case at several resolutions (cells per
diameter), stops each run when the gap to the floor closes to one sphere radius (no contact
model), and writes a table (markdown, stdout) and a PNG of the trajectory and velocity.

    NUMBA_NUM_THREADS=2 .venv/bin/python benchmarks/validate_settling.py --case E4 --cells 8 12 \\
        --png docs/validation_settling.png
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np

from engine.scene import Scene
from engine.simulation import Simulation

D, RHO_P = 15e-3, 1120.0
BOX = (0.1, 0.1, 0.16)
RELEASE = 0.120 + 0.5 * D
CASES = {  # ten Cate et al. (2002), Table 1: rho_f (kg/m3), mu (Pa s), u_inf (m/s), Re
    "E1": (970.0, 0.373, 0.038, 1.5),
    "E2": (965.0, 0.212, 0.060, 4.1),
    "E3": (962.0, 0.113, 0.091, 11.6),
    "E4": (960.0, 0.058, 0.128, 31.9),
}


def scene(case: str, numerics: dict[str, Any]) -> Scene:
    """Case ``case`` of ten Cate et al. with the numerics given (cells, fidelity, cfl ...)."""
    rho_f, mu, _, _ = CASES[case]
    return Scene.model_validate({
        "name": f"ten_cate_{case}",
        "fluid": {"density": rho_f, "kinematic_viscosity": mu / rho_f},
        "domain": {"kind": "box", "size": list(BOX),
                   "walls": ["x-", "x+", "y-", "y+", "z-", "z+"]},
        "gravity": [0.0, 0.0, -9.81],
        "species": [{"name": "sphere", "diameter": D, "density": RHO_P}],
        "particles": [{"species": "sphere", "position": [0.05, 0.05, RELEASE]}],
        "collisions": {"enabled": False},
        "numerics": numerics,
        "run": {"t_end": 10.0},
    })


def run(case: str, numerics: dict[str, Any], t_max: float) -> dict[str, Any]:
    sim = Simulation(scene(case, numerics))
    t, z, w = [0.0], [RELEASE], [0.0]
    start = time.perf_counter()
    while sim.t < t_max and sim.particles.position[0, 2] > D:
        sim.step()
        t.append(sim.t)
        z.append(sim.particles.position[0, 2])
        w.append(sim.particles.velocity[0, 2])
    return {"t": np.array(t), "z": np.array(z), "w": np.array(w),
            "wall_s": time.perf_counter() - start, "grid": sim.grid.shape, "steps": sim.step_count}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--case", choices=sorted(CASES), default="E4")
    parser.add_argument("--cells", type=int, nargs="+", default=[8, 12, 16])
    parser.add_argument("--t-max", type=float, default=2.0)
    parser.add_argument("--png", type=Path)
    args = parser.parse_args()
    _, _, u_inf, re = CASES[args.case]
    results = {c: run(args.case, {"cells_per_diameter": c}, args.t_max) for c in args.cells}
    print(f"ten Cate et al. (2002) case {args.case}: Re = {re}, u_inf = {u_inf} m/s")
    print("| cells per d | grid | steps | max settling speed (m/s) | error vs u_inf | wall s |")
    print("| --- | --- | ---: | ---: | ---: | ---: |")
    for c, r in results.items():
        top = float(-np.min(r["w"]))
        print(f"| {c} | {'x'.join(map(str, r['grid']))} | {r['steps']} | {top:.4f} | "
              f"{100 * (top / u_inf - 1):+.1f} % | {r['wall_s']:.0f} |")
    if args.png:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(9, 3.6))
        for c, r in results.items():
            ax1.plot(r["t"], (r["z"] - 0.5 * D) * 1e3, label=f"{c} cells/d")
            ax2.plot(r["t"], -np.asarray(r["w"]), label=f"{c} cells/d")
        ax2.axhline(u_inf, color="k", ls="--", lw=1, label="u_inf, ten Cate et al.")
        ax1.set(xlabel="t (s)", ylabel="gap to the floor (mm)", title=f"case {args.case}")
        ax2.set(xlabel="t (s)", ylabel="settling speed (m/s)")
        ax2.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(args.png, dpi=120)


if __name__ == "__main__":
    main()
