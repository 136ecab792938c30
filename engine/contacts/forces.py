"""Contact and lubrication forces on every particle from its Verlet list and the walls,
eqs (17)-(29): the geometry and kinematics of a pair (``pair_force``) and of a wall
(``wall_force``) around the one force law of ``laws`` (``contact_force``, ``lubrication_force``).

Walls are the record ``rigid.Walls`` (``Geometry.kernel_walls``): the plane walls, then the pipe.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from pipebed.engine.contacts.jit import parallel_and_serial
from pipebed.engine.contacts.laws import (
    REACH,
    ContactLaw,
    contact_force,
    cutoff,
    lubrication_force,
    pipe_curvature,
)
from pipebed.engine.contacts.neighbours import distance2, separation
from pipebed.engine.rigid import Walls

_Force = tuple[float, float, float, float, float, float, float, float, float]

_MARGIN = 1e-9
"""Relative margin of the early range tests of ``pair_force`` and ``wall_reach_bound`` over the
exact reach, so that rounding never drops a pair or wall the exact test keeps."""


@njit(cache=True)
def _pair_velocity(u: np.ndarray, w: np.ndarray, a: int, b: int, ra: float, rb: float, nx: float,
                   ny: float, nz: float) -> tuple[float, float, float]:  # fmt: skip
    """Velocity of a's contact point relative to b's: u_a - u_b + (R_a w_a + R_b w_b) x n."""
    ox = ra * w[a, 0] + rb * w[b, 0]
    oy = ra * w[a, 1] + rb * w[b, 1]
    oz = ra * w[a, 2] + rb * w[b, 2]
    return (u[a, 0] - u[b, 0] + oy * nz - oz * ny, u[a, 1] - u[b, 1] + oz * nx - ox * nz,
            u[a, 2] - u[b, 2] + ox * ny - oy * nx)  # fmt: skip


@njit(cache=True)
def _wall_velocity(u: np.ndarray, w: np.ndarray, i: int, ri: float, nx: float, ny: float,
                   nz: float) -> tuple[float, float, float]:  # fmt: skip
    """Velocity of i's contact point against a wall at rest: u_i + R_i w_i x n."""
    return (u[i, 0] + ri * (w[i, 1] * nz - w[i, 2] * ny),
            u[i, 1] + ri * (w[i, 2] * nx - w[i, 0] * nz),
            u[i, 2] + ri * (w[i, 0] * ny - w[i, 1] * nx))  # fmt: skip


@njit(cache=True, inline="always")
def pair_force(
    a: int,
    b: int,
    x: np.ndarray,
    u: np.ndarray,
    w: np.ndarray,
    um: np.ndarray,
    wm: np.ndarray,
    radius: np.ndarray,
    minv: np.ndarray,
    lengths: np.ndarray,
    periodic: np.ndarray,
    law: ContactLaw,
    h: float,
    dox: float,
    doy: float,
    doz: float,
) -> _Force:
    """Force of particle b on particle a (a < b), eqs (17)-(25).

    n = (x_b - x_a) / |x_b - x_a| (minimum image), gap h = |x_b - x_a| - R_a - R_b,
    contact-point relative velocity u_ab = u_a - u_b + (R_a w_a + R_b w_b) x n, u_n = u_ab . n;
    contact (h < 0): ``contact_force`` with m_e = (1/m_a + 1/m_b)^-1 (22);
    else lubrication (17'), (18') with eps = 2 h / (R_a + R_b), beta = min / max radius and the
    prefactor 6 pi mu max(R_a, R_b) (equal and opposite on b).
    Returns (F on a, c = n x F_t (torque on a: R_a c, on b: R_b c), new delta_t)."""
    z = 0.0
    sinv = minv[a] + minv[b]
    if sinv == 0.0:
        return z, z, z, z, z, z, z, z, z
    ra, rb = radius[a], radius[b]
    dx, dy, dz = separation(x, a, x, b, lengths, periodic)
    d2 = dx * dx + dy * dy + dz * dz
    # beyond the largest reach of any pair (``law.reach``, with a margin for rounding) the pair
    # is out of range whatever its own cut-off: skip the power of ``cutoff``
    far = ra + rb + (1.0 + _MARGIN) * law.reach
    if d2 >= far * far or d2 == 0.0:
        return z, z, z, z, z, z, z, z, z
    rm = 0.5 * (ra + rb)
    eps_dx = cutoff(law.eps_pp_dx, law.cdx_pp, law.q_pp, law.dx, rm)
    reach = ra + rb + (REACH * eps_dx * rm if law.lubrication else 0.0)
    if d2 >= reach * reach:
        return z, z, z, z, z, z, z, z, z
    d = math.sqrt(d2)
    nx, ny, nz = dx / d, dy / d, dz / d
    gap = d - ra - rb
    # relative velocity of the contact point, at the predicted end of the sub-step
    vx, vy, vz = _pair_velocity(u, w, a, b, ra, rb, nx, ny, nz)
    if gap >= 0.0:
        a1 = max(ra, rb)
        un = vx * nx + vy * ny + vz * nz
        c = lubrication_force(gap / rm, eps_dx, False, min(ra, rb) / a1, a1, un, law)
        return c * nx, c * ny, c * nz, z, z, z, z, z, z
    # mid-step contact-point velocity, for the spring increment
    mx, my, mz = _pair_velocity(um, wm, a, b, ra, rb, nx, ny, nz)
    return contact_force(1.0 / sinv, gap, nx, ny, nz, vx, vy, vz, mx, my, mz, law, h, dox, doy,
                         doz)  # fmt: skip


@njit(cache=True)
def wall_reach_bound(ri: float, law: ContactLaw) -> float:
    """A gap at or beyond which a sphere of radius R_i feels no wall (no lubrication, no
    contact), computed without a power: at least the exact reach REACH eps_dx R_i of
    ``wall_force`` (eps_dx of ``cutoff``), using t^q <= max(1, t) for the grid cut-off
    h_dx = c dx t^q, t = R_i / (4 dx), when 0 <= q <= 1; 0 without lubrication; the exact reach
    otherwise."""
    if not law.lubrication:
        return 0.0
    if law.cdx_pw > 0.0 and 0.0 <= law.q_pw <= 1.0:
        return (1.0 + _MARGIN) * REACH * law.cdx_pw * max(1.0, ri / (4.0 * law.dx))
    return REACH * cutoff(law.eps_pw_dx, law.cdx_pw, law.q_pw, law.dx, ri) * ri


@njit(cache=True, inline="always")
def wall_gap(i: int, k: int, x: np.ndarray, radius: np.ndarray, walls: Walls
             ) -> tuple[float, float, float, float]:  # fmt: skip
    """Gap and unit normal (from the particle towards the wall) for wall object k: the plane
    walls first (gap = sign (x_axis - position) - R), then the pipe (gap = R_pipe - |r_c| - R)."""
    if k < walls.axis.size:
        axis = walls.axis[k]
        sign = walls.sign[k]
        gap = sign * (x[i, axis] - walls.position[k]) - radius[i]
        return (gap, -sign if axis == 0 else 0.0, -sign if axis == 1 else 0.0,
                -sign if axis == 2 else 0.0)
    ry = x[i, 1] - walls.pipe_centre_y
    rz = x[i, 2] - walls.pipe_centre_z
    r = math.sqrt(ry * ry + rz * rz)
    if r == 0.0:
        return walls.pipe_radius - radius[i], 0.0, 0.0, 1.0
    return walls.pipe_radius - r - radius[i], 0.0, ry / r, rz / r


@njit(cache=True, inline="always")
def wall_force(
    i: int,
    k: int,
    x: np.ndarray,
    u: np.ndarray,
    w: np.ndarray,
    um: np.ndarray,
    wm: np.ndarray,
    radius: np.ndarray,
    minv: np.ndarray,
    walls: Walls,
    law: ContactLaw,
    h: float,
    dox: float,
    doy: float,
    doz: float,
) -> _Force:
    """Force of wall object k on particle i, eqs (17), (19)-(25) with m_e = m_i (22).

    n from the particle to the wall, u_iw = u_i + R_i w_i x n, u_n = u_iw . n;
    contact: ``contact_force``; else lubrication (17'), (19), eps = h / R_i, with the concave
    pipe's kappa (``pipe_curvature``) in the singular term.
    Returns (F, c = n x F_t (torque R_i c), new delta_t)."""
    z = 0.0
    if minv[i] == 0.0:
        return z, z, z, z, z, z, z, z, z
    ri = radius[i]
    gap, nx, ny, nz = wall_gap(i, k, x, radius, walls)
    if gap >= wall_reach_bound(ri, law):
        return z, z, z, z, z, z, z, z, z
    eps_dx = cutoff(law.eps_pw_dx, law.cdx_pw, law.q_pw, law.dx, ri)
    if gap >= (REACH * eps_dx * ri if law.lubrication else 0.0):
        return z, z, z, z, z, z, z, z, z
    vx, vy, vz = _wall_velocity(u, w, i, ri, nx, ny, nz)
    if gap >= 0.0:
        kappa = 1.0 if k < walls.axis.size else pipe_curvature(ri, walls.pipe_radius)
        un = vx * nx + vy * ny + vz * nz
        c = lubrication_force(gap / ri, eps_dx, True, kappa, ri, un, law)
        return c * nx, c * ny, c * nz, z, z, z, z, z, z
    mx, my, mz = _wall_velocity(um, wm, i, ri, nx, ny, nz)
    return contact_force(1.0 / minv[i], gap, nx, ny, nz, vx, vy, vz, mx, my, mz, law, h, dox,
                         doy, doz)  # fmt: skip


def compute_forces(
    x: np.ndarray,
    u: np.ndarray,
    w: np.ndarray,
    um: np.ndarray,
    wm: np.ndarray,
    radius: np.ndarray,
    minv: np.ndarray,
    nb_index: np.ndarray,
    nb_count: np.ndarray,
    nb_disp: np.ndarray,
    wall_disp: np.ndarray,
    lengths: np.ndarray,
    periodic: np.ndarray,
    walls: Walls,
    law: ContactLaw,
    h: float,
    force: np.ndarray,
    torque: np.ndarray,
) -> None:
    """F_i = sum_j (F_n + F_t + dF_lub)_ij + walls,  T_i = sum_j R_i (n_ij x F_t,ij)  (26)-(29),
    and the new springs.

    Each particle sums over its own neighbour list (no scatter, no race); a pair is always
    evaluated with the lower index first, so both particles get bit-identical opposite forces
    and identical copies of the pair's delta_t (stored in the orientation of the lower index)."""
    for i in prange(x.shape[0]):
        fx = fy = fz = 0.0
        tx = ty = tz = 0.0
        ri = radius[i]
        for s in range(nb_count[i]):
            j = np.int64(nb_index[i, s])
            a = min(np.int64(i), j)
            b = max(np.int64(i), j)
            sg = 1.0 if a == i else -1.0
            r = pair_force(a, b, x, u, w, um, wm, radius, minv, lengths, periodic, law, h,
                           nb_disp[i, s, 0], nb_disp[i, s, 1], nb_disp[i, s, 2])  # fmt: skip
            fx += sg * r[0]
            fy += sg * r[1]
            fz += sg * r[2]
            tx += ri * r[3]
            ty += ri * r[4]
            tz += ri * r[5]
            nb_disp[i, s, 0], nb_disp[i, s, 1], nb_disp[i, s, 2] = r[6], r[7], r[8]
        for k in range(wall_disp.shape[1]):
            r = wall_force(i, k, x, u, w, um, wm, radius, minv, walls, law, h,
                           wall_disp[i, k, 0], wall_disp[i, k, 1], wall_disp[i, k, 2])  # fmt: skip
            fx += r[0]
            fy += r[1]
            fz += r[2]
            tx += ri * r[3]
            ty += ri * r[4]
            tz += ri * r[5]
            wall_disp[i, k, 0], wall_disp[i, k, 1], wall_disp[i, k, 2] = r[6], r[7], r[8]
        force[i, 0], force[i, 1], force[i, 2] = fx, fy, fz
        torque[i, 0], torque[i, 1], torque[i, 2] = tx, ty, tz


compute_forces, compute_forces_serial = parallel_and_serial(compute_forces)


@njit(cache=True)
def _spring_energy(sinv: float, gap: float, disp: np.ndarray, i: int, s: int,
                   law: ContactLaw) -> float:  # fmt: skip
    """(k_n delta_n^2 + k_t |delta_t|^2) / 2 of one contact (gap < 0) of reduced mass 1 / sinv,
    delta_t = disp[i, s]; zero without contact."""
    if gap >= 0.0:
        return 0.0
    kn, kt = law.kn / sinv, law.kt / sinv
    t2 = disp[i, s, 0] ** 2 + disp[i, s, 1] ** 2 + disp[i, s, 2] ** 2
    return 0.5 * (kn * gap * gap + kt * t2)


@njit(parallel=True, cache=True)
def elastic_energy_kernel(
    x: np.ndarray,
    radius: np.ndarray,
    minv: np.ndarray,
    nb_index: np.ndarray,
    nb_count: np.ndarray,
    nb_disp: np.ndarray,
    wall_disp: np.ndarray,
    lengths: np.ndarray,
    periodic: np.ndarray,
    walls: Walls,
    law: ContactLaw,
) -> float:
    """E_el = sum_contacts (k_n delta_n^2 + k_t |delta_t|^2) / 2, each pair once."""
    e = 0.0
    for i in prange(x.shape[0]):
        ei = 0.0
        for s in range(nb_count[i]):
            j = nb_index[i, s]
            sinv = minv[i] + minv[j]
            if j < i or sinv == 0.0:
                continue
            gap = math.sqrt(distance2(x, i, x, j, lengths, periodic)) - radius[i] - radius[j]
            ei += _spring_energy(sinv, gap, nb_disp, i, s, law)
        if minv[i] > 0.0:
            for k in range(wall_disp.shape[1]):
                gap = wall_gap(i, k, x, radius, walls)[0]
                ei += _spring_energy(minv[i], gap, wall_disp, i, k, law)
        e += ei
    return e


@njit(parallel=True, cache=True)
def max_overlaps_kernel(
    x: np.ndarray,
    radius: np.ndarray,
    nb_index: np.ndarray,
    nb_count: np.ndarray,
    lengths: np.ndarray,
    periodic: np.ndarray,
    walls: Walls,
    n_obj: int,
    out: np.ndarray,
) -> None:
    """out[i, 0]: largest pp overlap of i over the smaller diameter; out[i, 1]: wall overlap over
    the diameter."""
    for i in prange(x.shape[0]):
        best = 0.0
        for s in range(nb_count[i]):
            j = nb_index[i, s]
            ov = radius[i] + radius[j] - math.sqrt(distance2(x, i, x, j, lengths, periodic))
            best = max(best, ov / (2.0 * min(radius[i], radius[j])))
        out[i, 0] = best
        best = 0.0
        for k in range(n_obj):
            best = max(best, -wall_gap(i, k, x, radius, walls)[0] / (2.0 * radius[i]))
        out[i, 1] = best
