"""Fluid step cost: ns per cell per time step (three RK3 stages) for the particle-free pipe.

    .venv/bin/python benchmarks/bench_fluid.py [--steps 10] [--grids 48x48x160,96x96x320]

For each grid it times the pipe (with the seamless wall forcing) and, in the same run, the same
grid as a triply periodic box (no wall forcing, no flow control) as the reference, and prints
the breakdown by part (advection-diffusion, wall forcing, pressure solve, correction). Then the
pressure solve alone on the pipe's grid (periodic on all sides: the wall forcing holds the fluid
outside the pipe), both ways, alternated in one run: y-z transforms with cyclic tridiagonal
lines along x (what the solver uses) against transforms along all three axes.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from numba import get_num_threads

from pipebed.engine.grid import Grid
from pipebed.engine.pressure import PoissonSolver
from pipebed.engine.scene import Scene
from pipebed.engine.simulation import Simulation


def scene_for(ny: int, nx: int, pipe: bool) -> Scene:
    dx = 6.25e-5 * 96 / ny
    width = ny * dx
    domain = ({"kind": "pipe", "diameter": width / 1.2, "length": nx * dx, "box_width": width}
              if pipe else {"kind": "periodic", "size": [nx * dx, width, width]})
    return Scene.model_validate({
        "fluid": {"density": 1000.0, "kinematic_viscosity": 1e-6}, "domain": domain,
        "flow": {"bulk_velocity": 0.1839}, "gravity": [0, 0, 0],
        "numerics": {"dx": dx, "dt": 8.154e-5 * 96 / ny}, "run": {"steps": 10**6},
    })


def measure(scene: Scene, steps: int) -> tuple[float, dict[str, float]]:
    sim = Simulation(scene)
    sim.run_steps(2)  # compile and warm up
    sim.timers.clear()
    start = time.perf_counter()
    sim.run_steps(steps)
    wall = time.perf_counter() - start
    per = 1e9 / (steps * sim.grid.n_cells)
    return wall * per, {k: v * per for k, v in sim.timers.items()}


def solve_times(grid: Grid, repeat: int) -> dict[str, float]:
    """ns per cell of one pressure solve, lines and transforms alternated (best of ``repeat``)."""
    rhs = np.random.default_rng(0).standard_normal(grid.shape)
    rhs -= rhs.mean()
    solvers = {"lines": PoissonSolver(grid), "transforms": PoissonSolver(grid, lines=False)}
    best = dict.fromkeys(solvers, float("inf"))
    for _ in range(repeat + 1):
        for name, solver in solvers.items():
            start = time.perf_counter()
            solver.solve(rhs)
            best[name] = min(best[name], time.perf_counter() - start)
    return {k: v * 1e9 / grid.n_cells for k, v in best.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--grids", default="48x48x160,96x96x320", help="ny x nz x nx list")
    args = ap.parse_args()
    print(f"threads: {get_num_threads()}; ns per cell per step (3 RK3 stages)")
    for spec in args.grids.split(","):
        ny, _, nx = (int(x) for x in spec.split("x"))
        pipe_total, pipe_parts = measure(scene_for(ny, nx, True), args.steps)
        box_total, box_parts = measure(scene_for(ny, nx, False), args.steps)
        print(f"\n{ny} x {ny} x {nx} = {ny * ny * nx:,} cells")
        print(f"  pipe (wall forcing): {pipe_total:7.1f} ns/cell/step")
        print(f"  periodic reference : {box_total:7.1f} ns/cell/step   "
              f"(pipe / reference = {pipe_total / box_total:.2f})")
        for part in sorted(set(pipe_parts) | set(box_parts)):
            print(f"    {part:20s} pipe {pipe_parts.get(part, 0.0):7.1f}   "
                  f"reference {box_parts.get(part, 0.0):7.1f}")
        solve = solve_times(Grid((nx, ny, ny), 1.0), args.steps)  # the pipe's box: periodic
        print(f"  one pressure solve: lines {solve['lines']:.1f} ns/cell, transforms "
              f"{solve['transforms']:.1f} ns/cell (lines / transforms = "
              f"{solve['lines'] / solve['transforms']:.2f})")


if __name__ == "__main__":
    main()
