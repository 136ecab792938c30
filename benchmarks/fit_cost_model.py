"""Fit the cost model of ``pipebed check`` (``engine/derived.py``) to the machine it runs on.

    NUMBA_NUM_THREADS=1 .venv/bin/python benchmarks/fit_cost_model.py [--cells 8 12 16] [--steps 3]

The estimate of a run's wall time is

    wall = steps * (N_cells * NS_PER_CELL_STEP + N_markers * NS_PER_MARKER_STEP
                    + 3 * substeps * N_particles * NS_PER_PARTICLE_SUBSTEP) * 1e-9 s.

Paper case 3 (the variants of ``bench_models.py``) separates the terms: the pipe without
particles has the cells' cost alone, without collisions the markers' cost on top, with all
models the contacts' cost on top. Each is timed over ``--steps`` steps after two warm-up steps,
at each resolution of ``--cells``, and the three constants are the non-negative least-squares
fit of the relative error over all of them. Case 1 (monodisperse) is not used in the fit: the
estimate's error on it checks the model. Prints the fitted constants, the constants in the
engine, and the estimate against the measured time for each run with both.
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np
from bench_models import variants
from numba import get_num_threads
from scipy.optimize import nnls

from pipebed.engine import derived
from pipebed.engine.scene import Scene
from pipebed.engine.simulation import Simulation


def measure(scene: Scene, steps: int) -> float:
    """Wall seconds per step of ``scene`` after two warm-up steps."""
    sim = Simulation(scene)
    sim.run_steps(2)
    t0 = time.perf_counter()
    sim.run_steps(steps)
    return (time.perf_counter() - t0) / steps


def terms(scene: Scene) -> tuple[int, int, int]:
    """Cells, markers and contact work (3 substeps particles; 0 without collisions)."""
    d = scene.derived()
    n_markers = sum(d.markers[n] * (d.counts_random[n] + d.counts_placed[n]) for n in d.markers)
    contacts = 3 * d.particle_substeps * d.n_particles if scene.collisions.enabled else 0
    return d.n_cells, n_markers, contacts


def estimate(t: tuple[int, int, int], ns: tuple[float, float, float]) -> float:
    return 1e-9 * sum(a * b for a, b in zip(t, ns, strict=True))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", type=float, nargs="+", default=[8.0, 12.0, 16.0])
    ap.add_argument("--steps", type=int, default=3)
    args = ap.parse_args()
    fit_names = ["no particles", "no collisions", "case 3, all models"]
    rows = []
    for cells in args.cells:
        scenes = variants(cells)
        for name in [*fit_names, "monodisperse (case 1)"]:
            rows.append((cells, name, terms(scenes[name]), measure(scenes[name], args.steps)))

    fit_rows = [r for r in rows if r[1] in fit_names]
    a = np.array([np.array(t, float) * 1e-9 / s for _, _, t, s in fit_rows])
    fitted = tuple(float(x) for x in nnls(a, np.ones(len(fit_rows)))[0])
    engine = (derived.NS_PER_CELL_STEP, derived.NS_PER_MARKER_STEP,
              derived.NS_PER_PARTICLE_SUBSTEP)

    print(f"{platform.processor() or platform.machine()}, {get_num_threads()} thread(s), "
          f"case 3 at {', '.join(f'{c:g}' for c in args.cells)} cells per large diameter, "
          f"{args.steps} steps each")
    print(f"{'constant':26s} {'fitted':>10s} {'in the engine':>14s}")
    for label, x, y in zip(("NS_PER_CELL_STEP", "NS_PER_MARKER_STEP", "NS_PER_PARTICLE_SUBSTEP"),
                           fitted, engine, strict=True):
        print(f"{label:26s} {x:10.1f} {y:14.1f}")
    print(f"\n{'cells/d':>7s} {'variant':24s} {'cells':>9s} {'markers':>9s} {'contacts':>9s} "
          f"{'s/step':>8s} {'fitted est.':>11s} {'engine est.':>11s}")
    for cells, name, t, s in rows:
        mark = "" if name in fit_names else "  (not fitted)"
        print(f"{cells:7g} {name:24s} {t[0]:9d} {t[1]:9d} {t[2]:9d} {s:8.3f} "
              f"{estimate(t, fitted) / s:10.2f}x {estimate(t, engine) / s:10.2f}x{mark}")


if __name__ == "__main__":
    main()
