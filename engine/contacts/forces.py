"""Contact and lubrication forces on every particle from its Verlet list and the walls,
eqs (17)-(29): the geometry and kinematics of a pair (``pair_force``) and of a wall
(``wall_force``) around the one force law of ``laws`` (``contact_force``, ``lubrication_force``).

Walls are the plane walls of ``Geometry.wall_array`` (rows [axis, position, sign]) followed by
the pipe, ``pipe`` = [R_pipe, y_c, z_c] (R_pipe = 0: none); wall object k < n_walls is a plane.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from pipebed.engine.contacts.laws import (
    REACH,
    ContactLaw,
    contact_force,
    cutoff,
    lubrication_force,
    pipe_curvature,
)
from pipebed.engine.contacts.neighbours import SERIAL_KERNEL, min_image

_Force = tuple[float, float, float, float, float, float, float, float, float]


@njit(cache=True)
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
    rm = 0.5 * (ra + rb)
    eps_dx = cutoff(law.eps_pp_dx, law.cdx_pp, law.q_pp, law.dx, rm)
    reach = ra + rb + (REACH * eps_dx * rm if law.lubrication else 0.0)
    dx = min_image(x[b, 0] - x[a, 0], lengths[0], periodic[0])
    dy = min_image(x[b, 1] - x[a, 1], lengths[1], periodic[1])
    dz = min_image(x[b, 2] - x[a, 2], lengths[2], periodic[2])
    d2 = dx * dx + dy * dy + dz * dz
    if d2 >= reach * reach or d2 == 0.0:
        return z, z, z, z, z, z, z, z, z
    d = math.sqrt(d2)
    nx, ny, nz = dx / d, dy / d, dz / d
    gap = d - ra - rb
    # relative velocity of the contact point, at the predicted end of the sub-step
    ox = ra * w[a, 0] + rb * w[b, 0]
    oy = ra * w[a, 1] + rb * w[b, 1]
    oz = ra * w[a, 2] + rb * w[b, 2]
    vx = u[a, 0] - u[b, 0] + oy * nz - oz * ny
    vy = u[a, 1] - u[b, 1] + oz * nx - ox * nz
    vz = u[a, 2] - u[b, 2] + ox * ny - oy * nx
    if gap >= 0.0:
        a1 = max(ra, rb)
        un = vx * nx + vy * ny + vz * nz
        c = lubrication_force(gap / rm, eps_dx, False, min(ra, rb) / a1, a1, un, law)
        return c * nx, c * ny, c * nz, z, z, z, z, z, z
    # mid-step contact-point velocity, for the spring increment
    ox = ra * wm[a, 0] + rb * wm[b, 0]
    oy = ra * wm[a, 1] + rb * wm[b, 1]
    oz = ra * wm[a, 2] + rb * wm[b, 2]
    mx = um[a, 0] - um[b, 0] + oy * nz - oz * ny
    my = um[a, 1] - um[b, 1] + oz * nx - ox * nz
    mz = um[a, 2] - um[b, 2] + ox * ny - oy * nx
    return contact_force(1.0 / sinv, gap, nx, ny, nz, vx, vy, vz, mx, my, mz, law, h, dox, doy,
                         doz)  # fmt: skip


@njit(cache=True)
def wall_gap(
    i: int, k: int, x: np.ndarray, radius: np.ndarray, walls: np.ndarray, pipe: np.ndarray
) -> tuple[float, float, float, float]:
    """Gap and unit normal (from the particle towards the wall) for wall object k: the plane
    walls first (gap = sign (x_axis - position) - R), then the pipe (gap = R_pipe - |r_c| - R)."""
    if k < walls.shape[0]:
        axis = int(walls[k, 0])
        sign = walls[k, 2]
        gap = sign * (x[i, axis] - walls[k, 1]) - radius[i]
        return (gap, -sign if axis == 0 else 0.0, -sign if axis == 1 else 0.0,
                -sign if axis == 2 else 0.0)
    ry = x[i, 1] - pipe[1]
    rz = x[i, 2] - pipe[2]
    r = math.sqrt(ry * ry + rz * rz)
    if r == 0.0:
        return pipe[0] - radius[i], 0.0, 0.0, 1.0
    return pipe[0] - r - radius[i], 0.0, ry / r, rz / r


@njit(cache=True)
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
    walls: np.ndarray,
    pipe: np.ndarray,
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
    gap, nx, ny, nz = wall_gap(i, k, x, radius, walls, pipe)
    eps_dx = cutoff(law.eps_pw_dx, law.cdx_pw, law.q_pw, law.dx, ri)
    if gap >= (REACH * eps_dx * ri if law.lubrication else 0.0):
        return z, z, z, z, z, z, z, z, z
    vx = u[i, 0] + ri * (w[i, 1] * nz - w[i, 2] * ny)
    vy = u[i, 1] + ri * (w[i, 2] * nx - w[i, 0] * nz)
    vz = u[i, 2] + ri * (w[i, 0] * ny - w[i, 1] * nx)
    if gap >= 0.0:
        kappa = 1.0 if k < walls.shape[0] else pipe_curvature(ri, pipe[0])
        un = vx * nx + vy * ny + vz * nz
        c = lubrication_force(gap / ri, eps_dx, True, kappa, ri, un, law)
        return c * nx, c * ny, c * nz, z, z, z, z, z, z
    mx = um[i, 0] + ri * (wm[i, 1] * nz - wm[i, 2] * ny)
    my = um[i, 1] + ri * (wm[i, 2] * nx - wm[i, 0] * nz)
    mz = um[i, 2] + ri * (wm[i, 0] * ny - wm[i, 1] * nx)
    return contact_force(1.0 / minv[i], gap, nx, ny, nz, vx, vy, vz, mx, my, mz, law, h, dox,
                         doy, doz)  # fmt: skip


@njit(cache=True)
def _forces_on(
    i: int,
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
    walls: np.ndarray,
    pipe: np.ndarray,
    law: ContactLaw,
    h: float,
    force: np.ndarray,
    torque: np.ndarray,
) -> None:
    """Force and torque on particle i (``compute_forces``), and its new springs."""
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
        nb_disp[i, s, 0] = r[6]
        nb_disp[i, s, 1] = r[7]
        nb_disp[i, s, 2] = r[8]
    for k in range(wall_disp.shape[1]):
        r = wall_force(i, k, x, u, w, um, wm, radius, minv, walls, pipe, law, h,
                       wall_disp[i, k, 0], wall_disp[i, k, 1], wall_disp[i, k, 2])  # fmt: skip
        fx += r[0]
        fy += r[1]
        fz += r[2]
        tx += ri * r[3]
        ty += ri * r[4]
        tz += ri * r[5]
        wall_disp[i, k, 0] = r[6]
        wall_disp[i, k, 1] = r[7]
        wall_disp[i, k, 2] = r[8]
    force[i, 0], force[i, 1], force[i, 2] = fx, fy, fz
    torque[i, 0], torque[i, 1], torque[i, 2] = tx, ty, tz


@njit(parallel=True, cache=True)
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
    walls: np.ndarray,
    pipe: np.ndarray,
    law: ContactLaw,
    h: float,
    force: np.ndarray,
    torque: np.ndarray,
) -> None:
    """F_i = sum_j (F_n + F_t + dF_lub)_ij + walls,  T_i = sum_j R_i (n_ij x F_t,ij)  (26)-(29).

    Each particle sums over its own neighbour list (no scatter, no race); a pair is always
    evaluated with the lower index first, so both particles get bit-identical opposite forces
    and identical copies of the pair's delta_t (stored in the orientation of the lower index)."""
    for i in prange(x.shape[0]):
        _forces_on(i, x, u, w, um, wm, radius, minv, nb_index, nb_count, nb_disp, wall_disp,
                   lengths, periodic, walls, pipe, law, h, force, torque)  # fmt: skip


@njit(**SERIAL_KERNEL)
def compute_forces_serial(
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
    walls: np.ndarray,
    pipe: np.ndarray,
    law: ContactLaw,
    h: float,
    force: np.ndarray,
    torque: np.ndarray,
) -> None:
    """``compute_forces`` on one thread, for small systems (``integration.SERIAL_BELOW``)."""
    for i in range(x.shape[0]):
        _forces_on(i, x, u, w, um, wm, radius, minv, nb_index, nb_count, nb_disp, wall_disp,
                   lengths, periodic, walls, pipe, law, h, force, torque)  # fmt: skip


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
    walls: np.ndarray,
    pipe: np.ndarray,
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
            d2 = 0.0
            for a in range(3):
                d = min_image(x[j, a] - x[i, a], lengths[a], periodic[a])
                d2 += d * d
            gap = math.sqrt(d2) - radius[i] - radius[j]
            if gap < 0.0:
                kn, kt = law.kn / sinv, law.kt / sinv
                t2 = nb_disp[i, s, 0] ** 2 + nb_disp[i, s, 1] ** 2 + nb_disp[i, s, 2] ** 2
                ei += 0.5 * (kn * gap * gap + kt * t2)
        if minv[i] > 0.0:
            for k in range(wall_disp.shape[1]):
                gap = wall_gap(i, k, x, radius, walls, pipe)[0]
                if gap < 0.0:
                    kn, kt = law.kn / minv[i], law.kt / minv[i]
                    t2 = wall_disp[i, k, 0] ** 2 + wall_disp[i, k, 1] ** 2 + wall_disp[i, k, 2] ** 2
                    ei += 0.5 * (kn * gap * gap + kt * t2)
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
    walls: np.ndarray,
    pipe: np.ndarray,
    n_obj: int,
    out: np.ndarray,
) -> None:
    """out[i, 0]: largest pp overlap of i over the smaller diameter; out[i, 1]: wall overlap over
    the diameter."""
    for i in prange(x.shape[0]):
        best = 0.0
        for s in range(nb_count[i]):
            j = nb_index[i, s]
            d2 = 0.0
            for a in range(3):
                d = min_image(x[j, a] - x[i, a], lengths[a], periodic[a])
                d2 += d * d
            ov = radius[i] + radius[j] - math.sqrt(d2)
            best = max(best, ov / (2.0 * min(radius[i], radius[j])))
        out[i, 0] = best
        best = 0.0
        for k in range(n_obj):
            best = max(best, -wall_gap(i, k, x, radius, walls, pipe)[0] / (2.0 * radius[i]))
        out[i, 1] = best
