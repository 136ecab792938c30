"""Cost of the contact sub-step loop alone (engine/contacts/) at 10^3, 10^4 and 10^5 spheres.

A dense bed proxy: spheres of d = 1 mm on a face-centred cubic lattice at solid fraction 0.735
(neighbours 0.2 % of d apart), jittered by 0.3 % of d so that about 4.5 of the 12 touch, with
random velocities of 1 cm/s, in a triply periodic box; the paper's collision parameters
(dt = 8.154e-5 s, lubrication on). Prints, per particle:

- ``advance``: one RK stage of 50 sub-steps through ``engine.contacts.advance`` (predictor,
  forces, corrector, and the Verlet-list rebuilds it needed), per sub-step;
- ``forces``: the force loop alone (``compute_forces``), per call (blocks of 50 calls);
- ``search``: one neighbour-list build from scratch (``build_neighbours``), per call (blocks of
  10 calls).

``forces`` and ``search`` call the kernel variant that ``advance`` uses for that many particles
(the serial twins below ``integration.SERIAL_BELOW`` particles; column ``kernels``).

Each figure is the best of a few repeated blocks (the machine is shared).

Run: ``NUMBA_NUM_THREADS=2 .venv/bin/python benchmarks/bench_contacts.py``
"""

from __future__ import annotations

import math
import time

import numba
import numpy as np

from pipebed.engine.contacts import ContactState, advance, lubrication_reach
from pipebed.engine.contacts.forces import compute_forces, compute_forces_serial
from pipebed.engine.contacts.integration import use_parallel
from pipebed.engine.contacts.laws import law_parameters
from pipebed.engine.contacts.neighbours import build_neighbours, build_neighbours_serial
from pipebed.engine.rigid import ContactParams, Geometry, Particles

D = 1e-3
FRACTION = 0.735
ZETA = (32.0 / 60.0, 8.0 / 60.0, 20.0 / 60.0)


def dense_bed(cells: int, seed: int = 0) -> tuple[Particles, Geometry]:
    """4 cells^3 spheres on an fcc lattice at solid fraction FRACTION, jittered by 0.3 % of d."""
    a = (4 * math.pi / 6 * D**3 / FRACTION) ** (1 / 3)
    base = np.array([[0, 0, 0], [0.5, 0.5, 0], [0.5, 0, 0.5], [0, 0.5, 0.5]])
    grid = np.stack(np.meshgrid(*[np.arange(cells)] * 3, indexing="ij"), -1).reshape(-1, 1, 3)
    rng = np.random.default_rng(seed)
    position = ((grid + base[None]) * a).reshape(-1, 3) + rng.normal(0, 0.003 * D, (4 * cells**3,
                                                                                   3))
    size = np.full(3, cells * a)
    p = Particles.create(np.mod(position, size), 0.5 * D, 2500.0,
                         velocity=rng.normal(0, 0.01, position.shape))  # fmt: skip
    return p, Geometry.periodic(size)


def best_of(fn: object, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def measure(cells: int, repeat: int) -> dict[str, float | str]:
    p, geometry = dense_bed(cells)
    n = len(p)
    params = ContactParams(fluid_dt=8.154e-5)
    state = ContactState()
    n_sub = 50
    advance(p, state, geometry, params, None, None, ZETA[0] * params.fluid_dt, n_sub)
    stage = best_of(
        lambda: advance(p, state, geometry, params, None, None, ZETA[1] * params.fluid_dt, n_sub),
        repeat,
    )
    law = law_parameters(params, float(p.radius.max()))
    parallel = use_parallel(n)
    force_kernel = compute_forces if parallel else compute_forces_serial
    search_kernel = build_neighbours if parallel else build_neighbours_serial
    walls = geometry.kernel_walls()
    xp, up, wp, um, wm, fnew, tnew = state.scratch
    h = ZETA[1] * params.fluid_dt / n_sub

    def forces() -> None:
        force_kernel(p.position, p.velocity, p.angular_velocity, p.velocity,
                     p.angular_velocity, p.radius, state.minv, state.nb_index,
                     state.nb_count, state.nb_disp, state.wall_disp, geometry.lengths,
                     geometry.periodic, walls, law, h, fnew, tnew)  # fmt: skip

    def search() -> None:
        search_kernel(p.position, p.radius, geometry.lengths, geometry.periodic, state.ncell,
                      lubrication_reach(params, float(p.radius.max())), state.skin,
                      state.cell_of, state.cell_start, state.cell_order, state.old_index,
                      state.old_count, state.nb_need)  # fmt: skip

    def block(fn: object, calls: int) -> object:
        def run() -> None:
            for _ in range(calls):
                fn()

        return run

    forces()
    search()
    t_forces = best_of(block(forces, n_sub), repeat) / n_sub
    t_search = best_of(block(search, 10), repeat) / 10
    contacts = int(np.count_nonzero(np.any(state.nb_disp != 0.0, axis=2))) / n
    return {
        "n": n,
        "kernels": f"parallel ({numba.get_num_threads()} threads)" if parallel else "serial",
        "neighbours": float(state.nb_count.mean()),
        "contacts": contacts,
        "advance": stage / n_sub / n * 1e9,
        "forces": t_forces / n * 1e9,
        "search": t_search / n * 1e9,
    }


def main() -> None:
    print(f"numba threads available: {numba.get_num_threads()}")
    header = ("n", "kernels", "neighbours/p", "contacts/p", "advance ns/p/sub-step",
              "forces ns/p", "search ns/p")  # fmt: skip
    print(" | ".join(header))
    for cells, repeat in ((6, 5), (14, 3), (29, 2)):
        r = measure(cells, repeat)
        print(f"{r['n']} | {r['kernels']} | {r['neighbours']:.1f} | {r['contacts']:.2f} | "
              f"{r['advance']:.0f} | {r['forces']:.0f} | {r['search']:.0f}")  # fmt: skip


if __name__ == "__main__":
    main()
