"""Initial particle configurations: random packing without overlap, and beds settled under gravity.

``random_positions`` is random sequential addition (larger spheres first) with a cell grid for
the overlap checks (the search of ``engine.contacts.neighbours``); ``settle`` lets the spheres
fall into a bed with the contact model of ``engine.contacts`` and a cheap drag law in place of
the fluid solver.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numba import njit

from pipebed.engine.contacts import ContactState, advance, max_overlaps
from pipebed.engine.contacts.neighbours import around, cell_coords, cell_index, distance2
from pipebed.engine.rigid import ContactParams, Geometry, Particles, Walls


@njit(cache=True)
def _fits(
    c: np.ndarray,
    r: float,
    radius: np.ndarray,
    position: np.ndarray,
    lengths: np.ndarray,
    periodic: np.ndarray,
    clearance: float,
    ncell: np.ndarray,
    cell_count: np.ndarray,
    cell_items: np.ndarray,
) -> bool:
    """Whether a sphere of radius r at c[0] keeps |c - x_j| >= r + R_j + clearance from every
    placed sphere j in the 27 cells around its own (``neighbours.around``, minimum image)."""
    ci, cj, ck = cell_coords(cell_index(c, 0, lengths, ncell), ncell)
    for t in range(27):
        cc = around(ci, cj, ck, t, ncell, periodic)
        if cc < 0:
            continue
        for p in range(cell_count[cc]):
            j = cell_items[cc, p]
            lim = r + radius[j] + clearance
            if distance2(position, j, c, 0, lengths, periodic) < lim * lim:
                return False
    return True


@njit(cache=True)
def _sequential_addition(
    radius: np.ndarray,
    lengths: np.ndarray,
    periodic: np.ndarray,
    walls: Walls,
    clearance: float,
    seed: int,
    max_attempts: int,
    ncell: np.ndarray,
    cell_count: np.ndarray,
    cell_items: np.ndarray,
    position: np.ndarray,
) -> int:
    """Random sequential addition in the given order: a candidate centre is drawn uniformly in the
    region where the sphere fits (inside the pipe: |r_c| <= R_pipe - R - clearance; off the plane
    walls by R + clearance) and kept if |x_i - x_j| >= R_i + R_j + clearance for every placed j
    (``_fits``: cell grid of cells at least 2 R_max + clearance wide).
    Returns the number placed (stops at the first sphere not placed in max_attempts draws)."""
    np.random.seed(seed)  # noqa: NPY002 (Numba has only the legacy generator in nopython code)
    cap = cell_items.shape[1]
    pipe_r = walls.pipe_radius
    lo = np.zeros(3)
    hi = np.zeros(3)
    c = np.zeros((1, 3))
    for i in range(radius.shape[0]):
        r = radius[i]
        for a in range(3):
            lo[a], hi[a] = 0.0, lengths[a]
            if not periodic[a]:
                lo[a], hi[a] = r + clearance, lengths[a] - r - clearance
        for k in range(walls.axis.size):
            a = walls.axis[k]
            if walls.sign[k] > 0.0:
                lo[a] = max(lo[a], walls.position[k] + r + clearance)
            else:
                hi[a] = min(hi[a], walls.position[k] - r - clearance)
        r_fit = pipe_r - r - clearance
        if (pipe_r > 0.0 and r_fit < 0.0) or np.any(hi < lo):
            return i
        placed = False
        for _ in range(max_attempts):
            for a in range(3):
                c[0, a] = lo[a] + (hi[a] - lo[a]) * np.random.random()  # noqa: NPY002
            if pipe_r > 0.0:
                rr = r_fit * math.sqrt(np.random.random())  # noqa: NPY002
                th = 2.0 * math.pi * np.random.random()  # noqa: NPY002
                c[0, 1] = walls.pipe_centre_y + rr * math.cos(th)
                c[0, 2] = walls.pipe_centre_z + rr * math.sin(th)
            if not _fits(c, r, radius, position, lengths, periodic, clearance, ncell, cell_count,
                         cell_items):  # fmt: skip
                continue
            cc = cell_index(c, 0, lengths, ncell)
            if cell_count[cc] >= cap:
                continue
            cell_items[cc, cell_count[cc]] = i
            cell_count[cc] += 1
            position[i, 0], position[i, 1], position[i, 2] = c[0, 0], c[0, 1], c[0, 2]
            placed = True
            break
        if not placed:
            return i
    return radius.shape[0]


def random_positions(
    geometry: Geometry,
    diameters: list[float],
    counts: list[int],
    seed: int,
    clearance: float = 0.0,
    max_attempts: int = 20000,
) -> tuple[np.ndarray, np.ndarray]:
    """Random non-overlapping positions for ``counts[s]`` spheres of ``diameters[s]`` each,
    inside the pipe or the box (off its walls), placed larger species first; ``clearance`` (m) is
    a minimum gap kept between spheres and to the walls. The same seed gives the same spheres.

    Returns (position (n, 3), species (n,) int32), grouped by species in the order given.
    Raises ValueError (saying how many were placed) when a sphere finds no room in
    ``max_attempts`` random draws."""
    if len(diameters) != len(counts):
        raise ValueError("diameters and counts differ in length")
    if any(c < 0 for c in counts) or any(d <= 0.0 for d in diameters):
        raise ValueError("counts must be >= 0 and diameters > 0")
    species = np.repeat(np.arange(len(counts), dtype=np.int32), counts)
    n = len(species)
    if n == 0:
        return np.zeros((0, 3)), species
    radius_by_species = 0.5 * np.asarray(diameters, dtype=np.float64)
    order = np.argsort(-radius_by_species[species], kind="stable")
    radius = radius_by_species[species][order]
    r_max, r_min = float(radius.max()), float(radius.min())
    width = 2.0 * r_max + clearance
    ncell = np.maximum(1, np.floor(geometry.lengths / width)).astype(np.int64)
    cell = geometry.lengths / ncell
    cap = int(np.prod(cell) / (4.0 / 3.0 * math.pi * r_min**3)) + 4
    cell_count = np.zeros(int(np.prod(ncell)), dtype=np.int64)
    cell_items = np.zeros((cell_count.size, cap), dtype=np.int64)
    placed_pos = np.zeros((n, 3))
    placed = _sequential_addition(
        radius, geometry.lengths, geometry.periodic, geometry.kernel_walls(), clearance,
        int(seed), int(max_attempts), ncell, cell_count, cell_items, placed_pos,
    )  # fmt: skip
    if placed < n:
        s = species[order[placed]]
        volume = float(np.sum(4.0 / 3.0 * math.pi * radius**3)) / geometry.fluid_volume()
        raise ValueError(
            f"placed only {placed} of {n} spheres (stuck at species {s}, diameter "
            f"{diameters[s]:.3g} m); the request fills {100 * volume:.1f} % of the volume"
        )
    position = np.empty((n, 3))
    position[order] = placed_pos
    return position, species


@dataclass
class SettleInfo:
    """What ``settle`` did: simulated ``time`` (s), final ``kinetic_energy`` (J), ``steps`` (of
    length dt), ``at_rest`` (the kinetic energy fell below the threshold), ``max_overlap``
    (largest overlap seen at the checks, over the (smaller) diameter)."""

    time: float
    kinetic_energy: float
    steps: int
    at_rest: bool
    max_overlap: float


def _local_fraction(particles: Particles, geometry: Geometry, width: float) -> np.ndarray:
    """Solid fraction of the cubic bin (side about ``width``) that holds each particle."""
    ncell = np.maximum(1, np.floor(geometry.lengths / width)).astype(np.int64)
    idx = np.clip(np.floor(particles.position / geometry.lengths * ncell).astype(np.int64), 0,
                  ncell - 1)  # fmt: skip
    flat = (idx[:, 0] * ncell[1] + idx[:, 1]) * ncell[2] + idx[:, 2]
    solid = np.bincount(flat, weights=particles.volume, minlength=int(np.prod(ncell)))
    return solid[flat] / float(np.prod(geometry.lengths / ncell))


def settle(
    particles: Particles,
    geometry: Geometry,
    params: ContactParams,
    fluid_density: float,
    fluid_viscosity: float,
    gravity: list[float] | np.ndarray,
    t_max: float,
    *,
    dt: float | None = None,
    n_sub: int = 5,
    ke_tol: float = 1e-6,
    check_every: int = 20,
    richardson_zaki: float = 4.65,
    max_overlap: float = 0.01,
    restitution: float | None = 0.3,
    state: ContactState | None = None,
) -> SettleInfo:
    """Settles the particles (in place) into a bed under gravity, until at rest or ``t_max``.

    Each step of length dt (default ``params.fluid_dt``, so a collision lasts the run's N dt)
    is one ``engine.contacts.advance`` stage of ``n_sub`` sub-steps whose fluid increments are
    the net weight g' = (1 - rho_f / rho_p) g and a drag against fluid at rest, implicit over the
    step (stable for any dt):

        u <- (u + g' dt) / (1 + beta dt),   w <- w / (1 + dt pi mu d^3 / I)
        beta = max(3 pi mu d (1 + 0.15 Re^0.687) / (1 - phi)^(n - 1), m |g'| / v_cap) / m

    Schiller-Naumann's drag at Re = rho_f |u| d / mu (``fluid_viscosity`` is the dynamic
    viscosity mu, Pa s) with a Richardson-Zaki hindrance of exponent n = ``richardson_zaki`` at
    the local solid fraction phi (bins two large diameters wide, phi <= 0.6). The floor on the
    drag caps the fall speed at v_cap (below): a linear spring-dashpot
    impact at speed v overlaps by at most v T_c / pi, so the transient overlaps stay below
    ``max_overlap`` times the smallest diameter (the settling is a preparation, its speed is not
    physics; the factor 1/2 in v_cap = max_overlap pi d_min / (2 T_c) is a margin for spheres
    that land together). At rest: kinetic energy below ``ke_tol`` times sum m |g'| d (checked every
    ``check_every`` steps, where the largest overlap is also recorded). ``restitution`` (if not
    None and lower than the scene's e_n) replaces e_n while settling: the stronger damping brings
    the bed to rest sooner and with less overshoot; ``n_sub`` sub-steps per step make a
    collision span N n_sub sub-steps (40 by default)."""
    n = len(particles)
    step = params.fluid_dt if dt is None else float(dt)
    if n == 0:
        return SettleInfo(0.0, 0.0, 0, True, 0.0)
    state = ContactState() if state is None else state
    if restitution is not None and restitution < params.restitution_normal:
        params = replace(params, restitution_normal=restitution)
    g = np.asarray(gravity, dtype=np.float64)
    mass, inertia = particles.mass, particles.inertia
    d = 2.0 * particles.radius
    g_net = (1.0 - fluid_density / particles.density)[:, None] * g[None, :]
    e_ref = float(np.sum(mass * np.linalg.norm(g_net, axis=1) * d))
    beta_rot = step * math.pi * fluid_viscosity * d**3 / inertia
    v_cap = 0.5 * max_overlap * math.pi * float(d.min()) / params.contact_time
    drag_floor = mass * np.linalg.norm(g_net, axis=1) / v_cap
    width = 4.0 * float(particles.radius.max())
    steps, overlap, ke = 0, 0.0, particles.kinetic_energy()
    at_rest = False
    while steps * step < t_max:
        if steps % check_every == 0:
            overlap = max(overlap, *max_overlaps(particles, state, geometry, params))
            ke = particles.kinetic_energy()
            if steps > 0 and ke < ke_tol * e_ref:
                at_rest = True
                break
        u = particles.velocity
        phi = np.minimum(_local_fraction(particles, geometry, width), 0.6)
        re = fluid_density * np.linalg.norm(u, axis=1) * d / fluid_viscosity
        drag = 3.0 * math.pi * fluid_viscosity * d * (1.0 + 0.15 * re**0.687)
        beta = step * np.maximum(drag / (1.0 - phi) ** (richardson_zaki - 1.0), drag_floor) / mass
        dv = (u + g_net * step) / (1.0 + beta)[:, None] - u
        w = particles.angular_velocity
        dw = w / (1.0 + beta_rot)[:, None] - w
        advance(particles, state, geometry, params, dv, dw, step, n_sub)
        steps += 1
    else:
        ke = particles.kinetic_energy()
    overlap = max(overlap, *max_overlaps(particles, state, geometry, params))
    return SettleInfo(steps * step, ke, steps, at_rest or ke < ke_tol * e_ref, overlap)
