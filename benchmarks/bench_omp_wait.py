"""How long OpenMP's idle threads spin, and the particle-free pipe's step (issue 15, lever 2).

    NUMBA_NUM_THREADS=2 .venv/bin/python benchmarks/bench_omp_wait.py \
        [--grid 320x96x96] [--steps 7] [--rounds 3] [--variants default,GOMP_SPINCOUNT=0,...]

FFTW's threads (the pyfftw wheel's own libgomp) and Numba's (its ``omp`` layer) take turns in
every stage: after its parallel region each runtime's threads spin for a while before they
sleep, and spin on the cores that the other runtime's next region needs. GOMP_SPINCOUNT and
OMP_WAIT_POLICY set that spin (the engine sets GOMP_SPINCOUNT=0 unless it is set), and are read
once, when a runtime starts: so each variant runs
in a process of its own (this script with ``--child``), the variants in turn, ``--rounds``
times, the order reversed every other round. Each child steps the pipe (three RK3 stages,
seamless wall, flow-rate control) ``--steps`` times after two warm-up steps and prints the
median step and its parts, in ns per cell and in field copies (``np.copyto`` of one float64
field, timed in the same child).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

VARIANTS = "default,GOMP_SPINCOUNT=300000,GOMP_SPINCOUNT=10000,OMP_WAIT_POLICY=PASSIVE"
"""``default`` is the engine's own GOMP_SPINCOUNT=0 (engine/__init__.py); 300000 is libgomp's
default, the spin before the engine set it."""


def child(shape: tuple[int, int, int], steps: int) -> dict[str, float]:
    """Median seconds of a step and of each part, and of one field copy."""
    from bench_fluid import scene_for

    from pipebed.engine.simulation import Simulation

    nx, ny, _ = shape
    sim = Simulation(scene_for(ny, nx, True))
    sim.run_steps(2)  # compile, plan and warm up
    rounds = []
    for _ in range(steps):
        sim.timers.clear()
        start = time.perf_counter()
        sim.step()
        rounds.append({**sim.timers, "step": time.perf_counter() - start})
    src = np.random.default_rng(0).standard_normal(shape)
    dst = np.empty_like(src)
    copies = []
    for _ in range(31):
        start = time.perf_counter()
        np.copyto(dst, src)
        copies.append(time.perf_counter() - start)
    out = {k: float(np.median([r[k] for r in rounds])) for k in rounds[0]}
    out["copy"] = float(np.median(copies[1:]))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--grid", default="320x96x96", help="nx x ny x nz")
    ap.add_argument("--steps", type=int, default=7)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--variants", default=VARIANTS,
                    help="comma-separated: 'default' or NAME=VALUE set in the child")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    shape = tuple(int(x) for x in args.grid.split("x"))
    if args.child:
        print(json.dumps(child(shape, args.steps)))  # type: ignore[arg-type]
        return
    variants = args.variants.split(",")
    results: dict[str, list[dict[str, float]]] = {v: [] for v in variants}
    for r in range(args.rounds):
        for variant in variants[:: 1 if r % 2 == 0 else -1]:
            env = {**os.environ}
            for name in ("GOMP_SPINCOUNT", "OMP_WAIT_POLICY"):
                env.pop(name, None)
            if variant != "default":
                name, value = variant.split("=", 1)
                env[name] = value
            out = subprocess.run([sys.executable, __file__, "--child", "--grid", args.grid,
                                  "--steps", str(args.steps)], env=env, check=True,
                                 capture_output=True, text=True).stdout
            results[variant].append(json.loads(out.splitlines()[-1]))
            print(f"  round {r}: {variant:24s} step "
                  f"{results[variant][-1]['step'] * 1e3:6.1f} ms", flush=True)
    n = int(np.prod(shape))
    print(f"\n{args.grid} = {n:,} cells; median over {args.rounds} processes of the per-process "
          f"medians (ns/cell/step, field copies of the same process in brackets)")
    parts = [k for k in results[variants[0]][0] if k != "copy"]
    for variant, runs in results.items():
        cells = "  ".join(
            f"{k} {np.median([r[k] for r in runs]) * 1e9 / n:6.1f} "
            f"({np.median([r[k] / r['copy'] for r in runs]):5.1f})" for k in parts)
        print(f"  {variant:24s} {cells}")


if __name__ == "__main__":
    main()
