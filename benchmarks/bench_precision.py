"""float32 against float64 fluid fields (``numerics.precision``), alternated in one run.

    NUMBA_NUM_THREADS=2 .venv/bin/python benchmarks/bench_precision.py [--steps 1] [--rounds 10]
        [--pipe 96x320] [--case3-cells 16]

Two problems, each built once per precision and stepped in turn (``--rounds`` rounds of
``--steps`` steps, after two warm-up steps; the best round per precision), with the breakdown by
part (``Simulation.timers``, each part's best round): the particle-free pipe of
benchmarks/bench_fluid.py (``--pipe`` ny x nx) and paper case 3 at ``--case3-cells`` cells per
large diameter (all models). Every time is also given in copies of one float64 field of the
pipe's grid, timed in the same run (the yardstick of issue 15). Then one pressure solve on the
pipe's grid in float32 with its line factors in float32 (what the solver keeps) against the same
solve with float64 factors, and the float64 solve, alternated.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np
from numba import get_num_threads

from pipebed.engine.grid import Grid
from pipebed.engine.pressure import PoissonSolver
from pipebed.engine.scene import Scene
from pipebed.engine.simulation import Simulation

ROOT = Path(__file__).resolve().parents[1]
PRECISIONS = ("float64", "float32")


def pipe_scene(ny: int, nx: int, precision: str) -> Scene:
    dx = 6.25e-5 * 96 / ny
    width = ny * dx
    return Scene.model_validate({
        "fluid": {"density": 1000.0, "kinematic_viscosity": 1e-6},
        "domain": {"kind": "pipe", "diameter": width / 1.2, "length": nx * dx,
                   "box_width": width},
        "flow": {"bulk_velocity": 0.1839}, "gravity": [0, 0, 0],
        "numerics": {"dx": dx, "dt": 8.154e-5 * 96 / ny, "precision": precision},
        "run": {"steps": 10**6},
    })


def case3_scene(cells: float, precision: str) -> Scene:
    return Scene.from_file(ROOT / "scenes" / "case3.toml", [
        f"numerics.cells_per_diameter={cells}", f'numerics.precision="{precision}"',
        "run.steps=1000000"])


def copy_time(shape: tuple[int, int, int], repeat: int = 30) -> float:
    """Best seconds of one copy of a float64 field of ``shape`` (padded)."""
    a = np.random.default_rng(0).standard_normal(tuple(n + 2 for n in shape))
    b = np.empty_like(a)
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        np.copyto(b, a)
        times.append(time.perf_counter() - t0)
    return min(times)


def alternate(scenes: dict[str, Scene], steps: int, rounds: int
              ) -> tuple[dict[str, tuple[float, dict[str, float], int]], list[float]]:
    """Per precision: the best round's seconds per step, each part's best round (seconds per
    step) and the cells; and each round's float32 / float64 time (paired: the two ran one
    after the other). The machine is shared: the best of alternated rounds, and the median of
    the paired ratios, are the figures least disturbed by the other load."""
    sims = {k: Simulation(s) for k, s in scenes.items()}
    for sim in sims.values():
        sim.run_steps(2)
    best = dict.fromkeys(sims, float("inf"))
    parts: dict[str, dict[str, float]] = {k: {} for k in sims}
    ratios = []
    for _ in range(rounds):
        now = {}
        for k, sim in sims.items():
            sim.timers.clear()
            t0 = time.perf_counter()
            sim.run_steps(steps)
            now[k] = (time.perf_counter() - t0) / steps
            best[k] = min(best[k], now[k])
            for part, seconds in sim.timers.items():
                parts[k][part] = min(parts[k].get(part, float("inf")), seconds / steps)
        ratios.append(now["float32"] / now["float64"])
    return {k: (best[k], parts[k], sim.grid.n_cells) for k, sim in sims.items()}, ratios


def show(title: str, measured: tuple[dict[str, tuple[float, dict[str, float], int]], list[float]],
         copy_s: float) -> None:
    result, ratios = measured
    print(f"\n{title}")
    ref = result["float64"][0]
    for k, (step, _, cells) in result.items():
        print(f"  {k}: {step * 1e3:8.1f} ms/step = {step * 1e9 / cells:6.1f} ns/cell/step = "
              f"{step / copy_s:6.1f} field copies ({step / ref:.2f} of float64)")
    print(f"  float32 / float64 per round: median {statistics.median(ratios):.2f}, range "
          f"{min(ratios):.2f}-{max(ratios):.2f}")
    for part in result["float64"][1]:
        vals = "   ".join(f"{k} {result[k][1].get(part, 0.0) / copy_s:6.1f}" for k in result)
        ratio = result["float32"][1].get(part, 0.0) / result["float64"][1][part]
        print(f"    {part:20s} field copies: {vals}   ({ratio:.2f})")


def solve_times(shape: tuple[int, int, int], repeat: int) -> dict[str, float]:
    """ns per cell of one pressure solve (median of ``repeat``, alternated)."""
    rhs = np.random.default_rng(0).standard_normal(shape)
    rhs -= rhs.mean()
    solvers = {"float64": PoissonSolver(Grid(shape, 1.0)),
               "float32": PoissonSolver(Grid(shape, 1.0, (), "float32"))}
    mixed = PoissonSolver(Grid(shape, 1.0, (), "float32"))
    mixed.inv, mixed.z, mixed.gamma, mixed.fact = (
        a.astype(np.float64) for a in (mixed.inv, mixed.z, mixed.gamma, mixed.fact))
    mixed._h2 = float(mixed._h2)
    solvers["float32, float64 factors"] = mixed
    inputs = {k: rhs.astype(s.dtype) for k, s in solvers.items()}
    times: dict[str, list[float]] = {k: [] for k in solvers}
    for _ in range(repeat + 1):
        for k, s in solvers.items():
            np.copyto(s.rhs, inputs[k])
            t0 = time.perf_counter()
            s.solve(s.rhs, overwrite=True)
            times[k].append(time.perf_counter() - t0)
    return {k: statistics.median(v[1:]) * 1e9 / np.prod(shape) for k, v in times.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=10)
    ap.add_argument("--pipe", default="96x320", help="ny x nx of the pipe")
    ap.add_argument("--case3-cells", type=float, default=16.0)
    args = ap.parse_args()
    ny, nx = (int(x) for x in args.pipe.split("x"))
    print(f"threads: {get_num_threads()}; {args.rounds} rounds of {args.steps} steps, "
          "float64 and float32 in turn")
    copy_s = copy_time((nx, ny, ny))
    print(f"yardstick: one copy of a float64 field of {nx} x {ny} x {ny}: {copy_s * 1e3:.2f} ms")
    pipe = alternate({k: pipe_scene(ny, nx, k) for k in PRECISIONS}, args.steps, args.rounds)
    show(f"particle-free pipe {ny} x {ny} x {nx}", pipe, copy_s)
    solve = solve_times((nx, ny, ny), 2 * args.rounds * args.steps)
    print("  one pressure solve, ns/cell: "
          + ", ".join(f"{k} {v:.1f}" for k, v in solve.items()))
    if args.case3_cells > 0:
        case3 = alternate({k: case3_scene(args.case3_cells, k) for k in PRECISIONS},
                          args.steps, args.rounds)
        show(f"paper case 3 at {args.case3_cells:g} cells per large diameter, all models",
             case3, copy_s)
    print(f"\nyardstick again: {copy_time((nx, ny, ny)) * 1e3:.2f} ms")


if __name__ == "__main__":
    main()
