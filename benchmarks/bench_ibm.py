"""Cost of the particle IBM per RK stage against the particle-free fluid stage (paper case 3).

Case 3 at 16 cells per large diameter: a 96 x 96 x 320 grid, 112 large spheres (d = 16 dx) and
240 small ones (d = 8 dx) placed at random in the pipe. Times (median of ``--repeat`` calls):
  - the fluid stage: one particle-free ``Simulation.step`` divided by three;
  - ``ParticleModel.stage`` (markers, interpolation, forcing, spreading, ghosts, (30)-(33),
    particle update) and each kernel alone;
  - the race-free slab-coloured spreading against the same kernel run on one slab (one thread).

    NUMBA_NUM_THREADS=2 .venv/bin/python benchmarks/bench_ibm.py [--repeat 5]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
import tomllib
from collections.abc import Callable
from pathlib import Path

import numba
import numpy as np

from pipebed.engine import ibm, rk3
from pipebed.engine.placement import random_positions
from pipebed.engine.rigid import Geometry, Particles
from pipebed.engine.scene import Scene
from pipebed.engine.simulation import Simulation

SCENE = Path(__file__).resolve().parents[1] / "scenes" / "case3.toml"


def _median(fn: Callable[[], object], repeat: int) -> float:
    fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", type=Path, default=SCENE)
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()

    data = tomllib.loads(args.scene.read_text())
    scene = Scene.model_validate(data)
    d = scene.derived()
    bare = {k: v for k, v in data.items() if k not in ("species", "particles")}
    bare["numerics"] = {"dx": d.dx, "dt": d.dt}
    bare["run"] = {"steps": 1000}
    sim = Simulation(Scene.model_validate(bare))
    grid = sim.grid
    step = _median(sim.step, args.repeat)
    fluid_stage = step / 3.0

    dom = scene.domain
    geometry = Geometry.pipe(dom.length, dom.width, dom.diameter)
    names = [s.name for s in scene.species]
    pos, species = random_positions(geometry, [s.diameter for s in scene.species],
                                    [d.counts_random[n] for n in names], seed=1)
    radius = np.array([0.5 * scene.species[s].diameter for s in species])
    particles = Particles.create(pos, radius, 2500.0, species)
    model = ibm.ParticleModel(grid, particles, rho_f=scene.fluid.density,
                              nu=scene.fluid.kinematic_viscosity, gravity=scene.gravity)
    u, v, w = sim.u.copy(), sim.v.copy(), sim.w.copy()
    zdt = rk3.ZETA[0] * d.dt
    particle_stage = _median(lambda: model.stage(u, v, w, 0, zdt), args.repeat)

    m = model
    pos_c = np.ascontiguousarray(particles.position)
    mom, ang = np.empty_like(pos_c), np.empty_like(pos_c)
    n_slabs = m._slab_start.size - 1
    serial_start = np.array([0, m.X.shape[0]], dtype=np.int64)
    order = np.arange(m.X.shape[0], dtype=np.int64)
    kernels = {
        "place + sort markers": lambda: (
            ibm.place_markers(pos_c, m.owner, m.offset, m.X),
            ibm.sort_into_slabs(m.X, m._axis, m.dx, grid.shape[m._axis],
                                int(m.periodic[m._axis]), n_slabs, m._order, m._slab_start)),
        "interpolate (3 components)": lambda: ibm.interpolate(
            u, v, w, m.X, m.dx, m.origin, m.periodic, m._U),
        "spread, slab-coloured, parallel": lambda: ibm.spread(
            u, v, w, m.X, m._F, m.dV, 0.0, m.dx, m.origin, m.periodic, m._order, m._slab_start),
        "spread, one slab (serial)": lambda: ibm.spread(
            u, v, w, m.X, m._F, m.dV, 0.0, m.dx, m.origin, m.periodic, order, serial_start),
        "internal integrals (32), (33)": lambda: ibm.internal_integrals(
            u, v, w, pos_c, m.radius, m.dx, m.origin, m.periodic, mom, ang),
    }
    timed = {name: _median(fn, args.repeat) for name, fn in kernels.items()}

    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"numba threads {numba.get_num_threads()}")
    print(f"grid {grid.shape}, {len(particles)} particles "
          f"({', '.join(f'{d.counts_random[n]} {n}' for n in names)}), "
          f"{m.X.shape[0]} markers (per particle: {sorted(set(m.n_markers.tolist()))}), "
          f"{n_slabs} slabs")
    print("| part | ms per stage | vs fluid stage |")
    print("| --- | ---: | ---: |")
    print(f"| fluid stage (step / 3, no particles) | {1e3 * fluid_stage:.1f} | 100 % |")
    print(f"| particle stage (ParticleModel.stage) | {1e3 * particle_stage:.1f} | "
          f"{100 * particle_stage / fluid_stage:.1f} % |")
    for name, t in timed.items():
        print(f"| - {name} | {1e3 * t:.1f} | {100 * t / fluid_stage:.1f} % |")


if __name__ == "__main__":
    main()
