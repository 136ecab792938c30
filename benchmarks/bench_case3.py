"""Paper case 3 at 16 cells per large diameter, all models, in field copies (issue 15's goal).

    NUMBA_NUM_THREADS=2 .venv/bin/python benchmarks/bench_case3.py [--cells 16] [--rounds 12]

One simulation of scenes/case3.toml (352 spheres from the seeded placement) takes two warm-up
steps, then ``--rounds`` rounds of two steps: one with the IBM's next-sphere cache hints
(``ibm.Spheres``, what the engine runs) and one without (the kernels as before them), in turn,
the order swapped every round; after each step, three copies of one float64 field of the
grid's cells (``np.copyto``, the yardstick of issue 15). Prints the median step and its parts
in ns per cell per step and in field copies (step / median copy), and the median ratio of the
paired steps. The hints change no value (tests/test_ibm.py), only when the lines are loaded.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

import numpy as np
from numba import get_num_threads

from pipebed.engine.scene import Scene
from pipebed.engine.simulation import Simulation

SCENE = Path(__file__).resolve().parents[1] / "scenes" / "case3.toml"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", type=float, default=16.0)
    ap.add_argument("--rounds", type=int, default=12)
    args = ap.parse_args()
    sim = Simulation(Scene.from_file(SCENE, [f"numerics.cells_per_diameter={args.cells}",
                                             "run.steps=1000000"]))
    model = sim.particle_model
    assert model is not None
    hints = model._spheres
    sim.run_steps(2)  # compile, plan, warm up
    src = np.random.default_rng(0).standard_normal(sim.grid.shape)
    dst = np.empty_like(src)
    steps: dict[str, list[dict[str, float]]] = {"hints": [], "no hints": []}
    copies = []
    for r in range(args.rounds):
        for mode in ("hints", "no hints")[:: 1 if r % 2 == 0 else -1]:
            model._spheres = hints if mode == "hints" else None
            sim.timers.clear()
            start = time.perf_counter()
            sim.step()
            steps[mode].append({**sim.timers, "step": time.perf_counter() - start})
            for _ in range(3):
                start = time.perf_counter()
                np.copyto(dst, src)
                copies.append(time.perf_counter() - start)
    model._spheres = hints
    copy = statistics.median(copies)
    per = 1e9 / sim.grid.n_cells
    print(f"case 3 at {args.cells:g} cells per large diameter, grid {sim.grid.shape}, "
          f"{len(sim.particles)} spheres; {get_num_threads()} threads, load average "
          f"{os.getloadavg()[0]:.1f}; {args.rounds} steps each, alternated")
    print(f"yardstick: one copy of a float64 field of {sim.grid.n_cells} cells, "
          f"{1e3 * copy:.2f} ms (median of {len(copies)})")
    print("| part | hints: ns/cell/step | copies | no hints: ns/cell/step | copies |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for part in ["step", *sorted(k for k in steps["hints"][0] if k != "step")]:
        cells = []
        for mode in ("hints", "no hints"):
            t = statistics.median(s[part] for s in steps[mode])
            cells += [f"{t * per:.1f}", f"{t / copy:.0f}"]
        print(f"| {part} | " + " | ".join(cells) + " |")
    ratio = statistics.median(a["step"] / b["step"]
                              for a, b in zip(steps["hints"], steps["no hints"], strict=True))
    print(f"hints / no hints, paired steps: median {ratio:.3f}")


if __name__ == "__main__":
    main()
