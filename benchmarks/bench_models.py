"""Only what the scene needs: the cost of each model, switched off one at a time.

    .venv/bin/python benchmarks/bench_models.py [--cells 8] [--steps 10]

Paper case 3 at a coarse resolution (all models), then without lubrication, without collisions,
monodisperse (case 1: large spheres only) and without particles (the fluid-only pipe). Prints ns
per cell per step with the breakdown by part, and the models each variant ran (the list the
store's attributes carry).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from numba import get_num_threads

from pipebed.engine.scene import Scene
from pipebed.engine.simulation import Simulation

SCENES = Path(__file__).resolve().parents[1] / "scenes"


def variants(cells: float) -> dict[str, Scene]:
    base = [f"numerics.cells_per_diameter={cells}", "run.steps=1000000"]
    case3 = Scene.from_file(SCENES / "case3.toml", base)
    no_particles = case3.model_dump(exclude_none=True)
    no_particles["species"] = []
    no_particles["numerics"].pop("cells_per_diameter")
    no_particles["numerics"]["dx"] = case3.species[0].diameter / cells
    return {
        "case 3, all models": case3,
        "no lubrication": Scene.from_file(SCENES / "case3.toml",
                                          base + ["collisions.lubrication=false"]),
        "no collisions": Scene.from_file(SCENES / "case3.toml",
                                         base + ["collisions.enabled=false"]),
        "monodisperse (case 1)": Scene.from_file(SCENES / "case1.toml", base),
        "no particles": Scene.model_validate(no_particles),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--cells", type=float, default=8.0)
    ap.add_argument("--steps", type=int, default=10)
    args = ap.parse_args()
    print(f"threads: {get_num_threads()}; ns per cell per step; {args.steps} steps each")
    reference = None
    for name, scene in variants(args.cells).items():
        sim = Simulation(scene)
        sim.run_steps(2)
        sim.timers.clear()
        t0 = time.perf_counter()
        sim.run_steps(args.steps)
        per = 1e9 / (args.steps * sim.grid.n_cells)
        total = (time.perf_counter() - t0) * per
        reference = reference or total
        parts = ", ".join(f"{k} {v * per:.0f}" for k, v in sorted(sim.timers.items()))
        n = len(sim.particles) if sim.particles is not None else 0
        print(f"{name:24s} {total:8.0f}  ({total / reference:.2f} of all models)  "
              f"{n} particles; {parts}")
        print(f"{'':24s} models: {', '.join(sim.models)}")


if __name__ == "__main__":
    main()
