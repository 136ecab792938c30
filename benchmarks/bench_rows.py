"""The predictor over the pipe's fluid rows only, and the parallel copy of the step's undo state
(issue 15), against every cell and ``np.copyto``, alternated step by step in one run.

    NUMBA_NUM_THREADS=2 .venv/bin/python benchmarks/bench_rows.py [--steps 9] [--grid 96x96x320]

Two simulations of the particle-free pipe (seamless wall, flow-rate control): ``before`` steps
every cell in the predictor (``RowExtent.whole``) and copies u, v, w, p for the undo of a failed
step with one-threaded ``np.copyto``; ``after`` is the engine as it is. Printed per part: median
ns/cell/step and field copies (one ``np.copyto`` of a float64 field of the grid, same run); then
the largest difference of the fields after the steps (0: the same bits).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from bench_fluid import scene_for
from bench_pressure import copy_time
from numba import get_num_threads

from pipebed.engine.fluid import RowExtent
from pipebed.engine.simulation import Simulation


class Before(Simulation):
    """Every cell stepped; the undo state copied by one thread."""

    def _keep_previous(self) -> None:
        if self._previous is None:
            self._previous = {k: np.empty_like(v) for k, v in self._kinematics().items()}
        for k, v in self._kinematics().items():
            np.copyto(self._previous[k], v)
        self._previous_clock = (self.t, self.step_count)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=9)
    ap.add_argument("--grid", default="96x96x320", help="ny x nz x nx")
    args = ap.parse_args()
    ny, _, nx = (int(x) for x in args.grid.split("x"))
    scene = scene_for(ny, nx, True)
    sims = {"before": Before(scene), "after": Simulation(scene)}
    sims["before"]._rows = RowExtent.whole(sims["before"].grid.shape)
    for sim in sims.values():
        sim.run_steps(2)  # compile, plan and warm up
    rounds: dict[str, list[dict[str, float]]] = {k: [] for k in sims}
    for r in range(args.steps):
        for name in list(sims)[:: 1 if r % 2 == 0 else -1]:
            sim = sims[name]
            sim.timers.clear()
            start = time.perf_counter()
            sim.step()
            rounds[name].append({**sim.timers, "step": time.perf_counter() - start})
    grid = sims["after"].grid
    per = 1e9 / grid.n_cells
    copy = copy_time(grid.shape, 30) * per
    print(f"threads {get_num_threads()}, {grid.shape}, one field copy {copy:.2f} ns/cell; "
          "median ns/cell/step (field copies)")
    for part in rounds["after"][0]:
        cols = [float(np.median([x[part] for x in rounds[k]])) * per for k in sims]
        print(f"  {part:22s} " + "  ".join(f"{k} {c:6.1f} ({c / copy:5.1f})"
                                          for k, c in zip(sims, cols, strict=True))
              + f"  after/before {cols[1] / cols[0]:.2f}")
    diff = max(float(np.abs(getattr(sims["before"], f) - getattr(sims["after"], f)).max())
               for f in ("u", "v", "w", "p"))
    print(f"largest difference of u, v, w, p after {args.steps + 2} steps: {diff:.1e}")


if __name__ == "__main__":
    main()
