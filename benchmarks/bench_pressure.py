"""Pressure solve and fluid step cost, before/after, side by side in one run (issue 15).

    NUMBA_NUM_THREADS=2 .venv/bin/python benchmarks/bench_pressure.py \
        [--grids 320x96x96,160x48x48] [--steps 7] [--repeat 9] [--stat median|min]

Every figure is also given in field copies: the time (same statistic) of ``np.copyto`` of one
float64 field of the grid's cells, taken in the same run (the yardstick of issue 15), so a
loaded machine inflates numerator and denominator alike. Per grid (nx x ny x nz) it prints:

1. the particle-free pipe's step (three RK3 stages, seamless wall, flow-rate control) with the
   pressure solver on scipy.fft, on pyFFTW as it was before the saved wisdom (FFTW_ESTIMATE
   plans, the lines one j at a time: "fftw before") and on pyFFTW now (FFTW_MEASURE plans from
   wisdom, the lines in blocks of ``LINE_BLOCK`` j), the simulations stepped in turn, by part
   (``Simulation.timers``), ``--stat`` over ``--steps`` rounds of one step each;
2. one projection (9)-(11) split into its passes, for these solvers on the pipe's box as it is
   (periodic in y and z: complex transforms), and on scipy.fft and pyFFTW for the box walled in
   y and z (real DCTs and real lines, lever 1), rounds alternated, ``--stat`` over
   ``--repeat``;
3. the passes that fusing the correction took out, timed alone: the padded copy of phi and its
   ghost fill that the correction read before, and the ghost fills of u, v, w, p that now run
   inside the correction's pass;
4. the tridiagonal lines alone (``_solve_lines``) per block of consecutive j (``--blocks``,
   ``LINE_BLOCK``), in float64 and float32, on data fresh from memory (a 320 MB array written
   before each round), block sizes alternated, ``--stat`` over ``--repeat`` rounds.
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable

import numpy as np
from bench_fluid import scene_for
from numba import get_num_threads

from pipebed.engine import pressure, wisdom
from pipebed.engine.boundary import PRESSURE, fill_ghosts, fill_velocity_ghosts
from pipebed.engine.grid import Grid
from pipebed.engine.pressure import PoissonSolver, _solve_lines, correct, divergence
from pipebed.engine.simulation import Simulation

BOXES = {"periodic y-z": (), "walled y-z": ("y-", "y+", "z-", "z+")}
STATISTIC: Callable[[list[float]], float] = np.median


def fftw_before(grid: Grid) -> PoissonSolver:
    """The pyFFTW solver as it was before the saved wisdom: FFTW_ESTIMATE plans, made without
    the process's wisdom (which an estimating planner would take) and without writing the
    machine's wisdom file, and the lines one j at a time."""
    wisdom.before_planning()  # the machine's file read now, not inside the block below
    planner, path = pressure.PLANNER, os.environ.get(wisdom.ENV)
    pressure.PLANNER, os.environ[wisdom.ENV] = "FFTW_ESTIMATE", ""
    try:
        with wisdom.alone((b"", b"", b"")):
            solver = PoissonSolver(grid, backend="fftw")
    finally:
        pressure.PLANNER = planner
        if path is None:
            del os.environ[wisdom.ENV]
        else:
            os.environ[wisdom.ENV] = path
    solver.line_block = 1
    return solver


SOLVERS: dict[str, Callable[[Grid], PoissonSolver]] = {
    "scipy": lambda grid: PoissonSolver(grid, backend="scipy"),
    "fftw before": fftw_before,
    "fftw": lambda grid: PoissonSolver(grid, backend="fftw"),
}
WALLED_SOLVERS = ("scipy", "fftw")


def copy_time(shape: tuple[int, int, int], repeat: int) -> float:
    """Median seconds of copying one float64 field of ``shape`` (the yardstick)."""
    src = np.random.default_rng(0).standard_normal(shape)
    dst = np.empty_like(src)
    times = []
    for _ in range(repeat + 1):
        start = time.perf_counter()
        np.copyto(dst, src)
        times.append(time.perf_counter() - start)
    return summary(times[1:])


def step_parts(shape: tuple[int, int, int], steps: int) -> dict[str, dict[str, float]]:
    """Seconds per step by part of the pipe, per solver, the simulations stepped in turn."""
    nx, ny, _ = shape
    sims = {}
    for name, solver in SOLVERS.items():
        sim = Simulation(scene_for(ny, nx, True))
        sim.pressure = solver(sim.grid)
        sim.run_steps(2)  # compile, plan and warm up
        sims[name] = sim
    rounds: dict[str, list[dict[str, float]]] = {b: [] for b in SOLVERS}
    names = list(SOLVERS)
    for r in range(steps):
        for backend in names[:: 1 if r % 2 == 0 else -1]:  # the order reversed in turn
            sim = sims[backend]
            sim.timers.clear()
            start = time.perf_counter()
            sim.step()
            parts = dict(sim.timers)
            parts["step"] = time.perf_counter() - start
            rounds[backend].append(parts)
    return {b: summaries(rs) for b, rs in rounds.items()}


def velocity_fields(grid: Grid) -> list[np.ndarray]:
    """u, v, w, p of ``grid``, every page written once (no first touch inside a timing)."""
    fields = [grid.zeros() for _ in range(4)]
    for f in fields:
        f.fill(0.0)
    return fields


def projection_parts(solver: PoissonSolver, fields: list[np.ndarray],
                     rng: np.random.Generator) -> list[dict[str, float]]:
    """Seconds of each pass of ``solver.project`` (the same calls in the same order), one round
    on a new random velocity with filled ghosts (written into ``fields`` before the clock)."""
    grid = solver.grid
    walled = solver.walled
    u, v, w, p = fields
    for a, f in enumerate((u, v, w)):
        f[1:-1, 1:-1, 1:-1] = rng.standard_normal(grid.shape)
        if walled[a]:
            np.moveaxis(f, a, 0)[grid.shape[a]] = 0.0
    fill_velocity_ghosts(u, v, w, walled)
    zeta_dt = 1e-3
    t = [time.perf_counter()]
    divergence(u, v, w, grid.dx, 1.0 / zeta_dt, solver.rhs)
    t.append(time.perf_counter())
    phi = solver.solve(solver.rhs, overwrite=True)
    t.append(time.perf_counter())
    correct(u, v, w, p, np.ascontiguousarray(phi), walled, grid.dx, zeta_dt)
    t.append(time.perf_counter())
    return [dict(zip(("divergence", "solve", "correction+ghosts"), np.diff(t), strict=True))]


def solve_split(solver: PoissonSolver, repeat: int) -> list[dict[str, float]]:
    """Seconds of the forward transforms, the lines and the inverse transforms of one solve."""
    walled, periodic = solver._axes()
    rhs = np.random.default_rng(1).standard_normal(solver.grid.shape)
    out = []
    for _ in range(repeat):
        np.copyto(solver.rhs, rhs)
        workers = get_num_threads()
        t0 = time.perf_counter()
        if solver.plans is not None:
            hat = solver.plans.forward()
        else:
            hat = solver._forward(solver.rhs, walled, periodic, workers, True)
        t1 = time.perf_counter()
        line = solver._x_line(hat[:, 0, 0] * solver._scale)
        _solve_lines(hat, solver.inv, solver.z, solver.gamma, solver.fact, solver._h2,
                     solver.cyclic, solver._s, solver.line_block)
        hat[:, 0, 0] = line
        t2 = time.perf_counter()
        if solver.plans is not None:
            solver.plans.inverse()
        else:
            solver._inverse(hat, walled, periodic, workers)
        t3 = time.perf_counter()
        out.append({"forward": t1 - t0, "lines": t2 - t1, "inverse": t3 - t2})
    return out


def line_blocks(shape: tuple[int, int, int], blocks: list[int],
                repeat: int) -> dict[str, dict[int, float]]:
    """Seconds of the lines of one solve of the pipe's box per dtype and block of j."""
    evict = np.empty(40_000_000)
    out = {}
    for dtype in ("float64", "float32"):
        solver = PoissonSolver(Grid(shape, 1.0, (), dtype))
        np.copyto(solver.rhs, np.random.default_rng(4).standard_normal(shape))
        spectrum = solver.plans.forward().copy()
        times: dict[int, list[float]] = {b: [] for b in blocks}
        for r in range(repeat + 1):
            for block in blocks[:: 1 if r % 2 == 0 else -1]:
                hat = solver.plans.hat
                np.copyto(hat, spectrum)
                evict[:] = 1.0
                start = time.perf_counter()
                _solve_lines(hat, solver.inv, solver.z, solver.gamma, solver.fact, solver._h2,
                             solver.cyclic, solver._s, block)
                if r:  # the first round compiles
                    times[block].append(time.perf_counter() - start)
        out[dtype] = {b: summary(t) for b, t in times.items()}
    return out


def summary(times: list[float]) -> float:
    """The statistic of ``--stat`` over rounds: the median, or the minimum (the least disturbed
    round, when other processes share the cores)."""
    return float(STATISTIC(times))


def summaries(rounds: list[dict[str, float]]) -> dict[str, float]:
    return {k: summary([r[k] for r in rounds]) for k in rounds[0]}


def alternate(variants: dict[str, Callable[[], list[dict[str, float]]]],
              repeat: int) -> dict[str, dict[str, float]]:
    """Run each variant one round at a time, in turn, ``repeat`` rounds; ``summary`` per part."""
    rounds: dict[str, list[dict[str, float]]] = {k: [] for k in variants}
    names = list(variants)
    for r in range(repeat):
        for name in names[:: 1 if r % 2 == 0 else -1]:  # the order reversed every other round
            rounds[name] += variants[name]()
    return {k: summaries(v) for k, v in rounds.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--grids", default="320x96x96,160x48x48", help="nx x ny x nz list")
    ap.add_argument("--steps", type=int, default=7)
    ap.add_argument("--repeat", type=int, default=9)
    ap.add_argument("--stat", choices=("median", "min"), default="median")
    ap.add_argument("--blocks", default="1,2,4,8,16,48", help="blocks of j for the lines")
    args = ap.parse_args()
    global STATISTIC
    STATISTIC = np.median if args.stat == "median" else np.min
    print(f"threads: {get_num_threads()}; {args.stat} over rounds")
    for spec in args.grids.split(","):
        shape = tuple(int(x) for x in spec.split("x"))
        n = int(np.prod(shape))
        copy = copy_time(shape, 4 * args.repeat)
        per_cell = 1e9 / n
        print(f"\n{spec} = {n:,} cells; one field copy {copy * 1e3:.2f} ms "
              f"= {copy * per_cell:.2f} ns/cell")

        def show(seconds: float, per_cell: float = per_cell, copy: float = copy) -> str:
            return f"{seconds * per_cell:6.1f} ns/cell {seconds / copy:6.1f} copies"

        steps = step_parts(shape, args.steps)  # type: ignore[arg-type]
        print("  pipe step (3 stages), rounds of one step:  " + " | ".join(SOLVERS) +
              " | fftw / fftw before")
        for part in steps["scipy"]:
            cells = " | ".join(show(steps[name][part]) for name in SOLVERS)
            ratio = steps["fftw"][part] / steps["fftw before"][part]
            print(f"    {part:20s} {cells} | {ratio:.2f}")

        rng = np.random.default_rng(2)
        solvers = {(box, name): make(Grid(shape, 1.0, walls))
                   for box, walls in BOXES.items() for name, make in SOLVERS.items()
                   if walls == () or name in WALLED_SOLVERS}
        fields = {box: velocity_fields(Grid(shape, 1.0, walls)) for box, walls in BOXES.items()}
        for (box, _), s in solvers.items():  # compile the kernels on each dtype and warm up
            projection_parts(s, fields[box], rng)
        proj = alternate({f"{box}, {backend}": (lambda s=s, f=fields[box]:
                                                projection_parts(s, f, rng))  # noqa: B023
                          for (box, backend), s in solvers.items()}, args.repeat)
        split = alternate({f"{box}, {backend}": (lambda s=s: solve_split(s, 1))
                           for (box, backend), s in solvers.items()}, args.repeat)
        print("  one projection by pass (ns/cell, field copies in brackets):")
        for name, parts in proj.items():
            total = sum(parts.values())
            cells = "  ".join(f"{k} {v * per_cell:5.1f} ({v / copy:4.1f})"
                              for k, v in (parts | split[name]).items())
            print(f"    {name:22s} total {total * per_cell:5.1f} ({total / copy:4.1f})  {cells}")

        phi = np.random.default_rng(3).standard_normal(shape)
        fields = [Grid(shape, 1.0).zeros() for _ in range(4)]
        walled = np.zeros(3, dtype=np.int64)
        removed: dict[str, list[float]] = {"phi": [], "ghosts": []}
        for _ in range(args.repeat + 1):
            start = time.perf_counter()
            fields[3][1:-1, 1:-1, 1:-1] = phi
            fill_ghosts(fields[3], PRESSURE, walled)
            middle = time.perf_counter()
            fill_velocity_ghosts(*fields[:3], walled)
            fill_ghosts(fields[3], PRESSURE, walled)
            removed["phi"].append(middle - start)
            removed["ghosts"].append(time.perf_counter() - middle)
        print("  passes the fused correction took out, timed alone (once per stage; periodic):")
        for name, label in (("phi", "padded copy of phi + its ghost fill"),
                            ("ghosts", "ghost fill of u, v, w, p (4 calls)")):
            print(f"    {label:36s} {show(summary(removed[name][1:]))}")

        blocks = [int(b) for b in args.blocks.split(",")]
        print("  the lines alone, fresh data, per block of j (LINE_BLOCK):")
        for dtype, by_block in line_blocks(shape, blocks, args.repeat).items():  # type: ignore[arg-type]
            for block, seconds in by_block.items():
                print(f"    {dtype} block {block:3d}  {seconds * 1e3:6.2f} ms  {show(seconds)}")

if __name__ == "__main__":
    main()
