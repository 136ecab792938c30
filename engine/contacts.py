"""Collisions and lubrication (method.md section 6) with the particle sub-steps of section 7.

Model (Costa et al. 2015, the corrected formulas of method.md):

- Lubrication (17), (18'), (19) for a gap h >= 0, switched on by ``ContactParams.lubrication``:
  dF = -6 pi mu a u_n [lambda(eps) - lambda(eps_dx)] n_ij, with eps clipped to eps_sigma below it
  and no correction at eps >= eps_dx or in contact (h < 0). A wall: a = R_i, eps = h / R_i,
  Brenner's lambda_pw (19); for the pipe wall h = R_pipe - |r_c| - R_i in the cross-section, the
  normal is radial, and the singular term carries the concave-gap factor kappa
  (``pipe_curvature``, +24 % for a 1 mm sphere in a 5 mm pipe). A pair: Jeffrey & Onishi's
  near-field terms in the relative normal velocity (18'), a = a_1 = max(R_i, R_j),
  beta = a_2 / a_1 <= 1, eps = xi = 2 h / (R_i + R_j); the singular term is
  6 pi mu (R_i R_j / (R_i + R_j))^2 u_n / h, symmetric in the radii; the O(xi ln xi) term, which
  is not, is the larger sphere's, and b gets exactly -F (momentum is conserved).
- Cut-offs: with a grid (``ContactParams.grid_spacing`` dx > 0) the correction starts at the gap
  h_dx = c dx (N / 8)^q below which the grid no longer resolves the squeeze flow (N = 2 R / dx
  cells per diameter, R = R_i for a wall, (R_i + R_j) / 2 for a pair; c, q measured by
  benchmarks/validate_squeeze.py, docs/validation_bounce.md; ``ContactParams.cutoff_gap``),
  eps_dx = h_dx / R; without a grid, Costa's radius fractions eps_pp,dx, eps_pw,dx.
  eps_sigma = 0.001 stays a fraction of the radius (roughness).
- Soft-sphere contact for an overlap delta_n = -h > 0, linear spring-dashpot (20)-(25) with the
  Coulomb cap on magnitudes (23), torques (27).

Unequal spheres (the two sizes of the paper) **[open]**: a pair uses its own radii R_i, R_j and
its own reduced mass m_e = (1/m_i + 1/m_j)^-1 (22) in k_n, eta_n, k_t, eta_t, and the unequal-radii
lubrication above. A fixed particle has infinite mass in m_e (like a wall).

Tangential history **[open]**: each contact keeps delta_t (the integral of the tangential
contact-point velocity), rotated into the current tangent plane (its length kept) every sub-step
and reset when the contact ends. When the trial force F_t = -k_t delta_t - eta_t u_t exceeds
mu_c |F_n| the force is capped on its magnitude and the spring is not loaded further while
sliding (delta_t keeps its previous length if the slip would stretch it, and k_t |delta_t| <=
mu_c |F_n|). This keeps the stored elastic energy from growing by itself: a dry gas never gains
energy, while gross sliding and sticking follow their analytic rebounds.

Time integration (34)-(36), Crank-Nicolson in the contact force made explicit as a
predictor-corrector with one force evaluation per sub-step (Heun's method, with the force of the
predicted state reused as the old force of the next sub-step):

    predictor   u* = u^{q-1} + du_fluid / r + h F^{q-1} / m,   x* = x^{q-1} + h (u^{q-1} + u*) / 2
    force       F^q = F(x*, u*)   (delta_t advanced with the mid-step velocity (u^{q-1} + u*) / 2)
    corrector   u^q = u^{q-1} + du_fluid / r + (h / 2) (F^q + F^{q-1}) / m              (34), (36)
                x^q = x^{q-1} + (h / 2) (u^q + u^{q-1})                                   (35)

x* - x^q = O(h^3), so the scheme is second order. It is stable for the spring while omega h < 2
(omega = pi / T_c at most: a collision takes T_c / h ~ 10^3 sub-steps) and for the lubrication
damping while h 6 pi mu a lambda(eps_sigma) / m_e < 2 (about 0.02 at the paper's values).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager

import numba
import numpy as np
from numba import njit, prange

from pipebed.engine.rigid import ContactParams, Geometry, Particles

_SEVEN_HALVES = 3.5  # 1 + 1/K^2 with K^2 = 2/5 (solid sphere), eq. (24)
# Below this many particles per thread a parallel region costs more than it saves (each sub-step
# opens two): small systems run the same kernels on fewer threads.
PARTICLES_PER_THREAD = 2000


@njit(cache=True)
def lambda_pp(eps: float, beta: float) -> float:
    """Jeffrey & Onishi (1984) near-field squeeze resistance in the relative normal velocity,
    eq. (18'): lambda_pp = g_1 / eps - g_2 ln eps - g_3 eps ln eps, eps = xi = 2 h / (a_1 + a_2),
    beta = a_2 / a_1, g_1 = 2 beta^2 / (1 + beta)^3, g_2 = beta (1 + 7 beta + beta^2) /
    (5 (1 + beta)^3), g_3 = beta (1 + 18 beta - 29 beta^2 + 18 beta^3 + beta^4) /
    (42 (1 + beta)^3); the force is -6 pi mu a_1 u_n lambda_pp.
    beta = 1: 1/(4 eps) - (9/40) ln eps - (3/112) eps ln eps."""
    b3 = (1.0 + beta) ** 3
    g1 = 2.0 * beta * beta / b3
    g2 = beta * (1.0 + 7.0 * beta + beta * beta) / (5.0 * b3)
    g3 = beta * (1.0 + beta * (18.0 + beta * (-29.0 + beta * (18.0 + beta)))) / (42.0 * b3)
    le = math.log(eps)
    return g1 / eps - g2 * le - g3 * eps * le


@njit(cache=True)
def lambda_pw(eps: float, kappa: float) -> float:
    """lambda_pw(eps) = kappa / eps - (1/5) ln eps - (1/21) eps ln eps, eq. (19), eps = h / a.

    ``kappa`` scales the singular term for a curved wall: 1 for a plane, ``pipe_curvature`` for
    the concave pipe wall."""
    le = math.log(eps)
    return kappa / eps - 0.2 * le - (1.0 / 21.0) * eps * le


@njit(cache=True)
def pipe_curvature(radius: float, pipe_radius: float) -> float:
    """kappa of a sphere of ``radius`` a inside a pipe of radius R_c (concave wall).

    Near contact the gap is h + x^2 / (2 R_x) + y^2 / (2 R_y) with R_x = a along the axis and
    R_y = a R_c / (R_c - a) in the azimuth. Reynolds' squeeze equation div(h^3 grad p) = -12 mu U
    has the exact solution p = 6 mu U / ((1/R_x + 1/R_y) h^2), whose force is
    6 pi mu U a^2 kappa / h, kappa = 2 (R_x R_y)^{3/2} / ((R_x + R_y) a^2) = 2 q^{3/2} / (1 + q),
    q = R_c / (R_c - a) (kappa = 1 for a plane; 1.242 for a 1 mm sphere in a 5 mm pipe)."""
    q = pipe_radius / (pipe_radius - radius)
    return 2.0 * q**1.5 / (1.0 + q)


@njit(cache=True)
def lubrication_factor(eps: float, eps_sigma: float, eps_dx: float, wall: bool, shape: float
                       ) -> float:  # fmt: skip
    """dF_lub / (-6 pi mu a u_n) of eq. (17): lambda(max(eps, eps_sigma)) - lambda(eps_dx) for
    0 <= eps < eps_dx, zero otherwise (and zero when eps_dx <= eps_sigma: a grid fine enough to
    resolve the gap down to the roughness needs no correction). For a wall lambda = lambda_pw (19)
    with kappa = ``shape``, eps = h / a; for a pair lambda = lambda_pp (18') with beta = ``shape``
    = a_2 / a_1 <= 1, eps = 2 h / (a_1 + a_2), and a = a_1 the larger radius."""
    if eps < 0.0 or eps >= eps_dx or eps_dx <= eps_sigma:
        return 0.0
    e = max(eps, eps_sigma)
    if wall:
        return lambda_pw(e, shape) - lambda_pw(eps_dx, shape)
    return lambda_pp(e, shape) - lambda_pp(eps_dx, shape)


@njit(cache=True)
def _cutoff(fraction: float, cdx: float, q: float, dx: float, radius: float) -> float:
    """eps_dx of (17): with a grid (cdx = c dx > 0) the cut-off gap h_dx = c dx (R / (4 dx))^q
    (= c dx (N / 8)^q, N = 2 R / dx cells per diameter) over R; without, the radius fraction."""
    if cdx > 0.0:
        return cdx * (radius / (4.0 * dx)) ** q / radius
    return fraction


@njit(cache=True)
def spring_dashpot(m_e: float, restitution: float, contact_time: float) -> tuple[float, float]:
    """(k, eta) of eq. (21): k = m_e (pi^2 + ln^2 e) / T_c^2, eta = -2 m_e ln e / T_c."""
    le = math.log(restitution)
    return m_e * (math.pi**2 + le * le) / contact_time**2, -2.0 * m_e * le / contact_time


def lubrication_reach(params: ContactParams, r_max: float) -> float:
    """The largest gap (m) at which a pair of spheres of radius at most ``r_max`` still feels
    lubrication: the grid cut-off h_pp,dx, or eps_pp,dx r_max without a grid; zero with
    lubrication off (the extra neighbour distance)."""
    if not params.lubrication:
        return 0.0
    gap = params.cutoff_gap(False, r_max)
    return gap if gap > 0.0 else params.eps_pp_dx * r_max


def kernel_parameters(params: ContactParams, r_max: float) -> np.ndarray:
    """The parameters as one float64 array for the kernels: [T_c, e_n, e_t, mu_c, mu, lubrication,
    eps_sigma, eps_pp_dx, eps_pw_dx, k_n / m_e, eta_n / m_e, k_t / m_e, eta_t / m_e,
    c_pp dx, c_pw dx, lubrication reach, dx, q_pp, q_pw] (k, eta of (21), (24), (25) per unit
    m_e; the grid cut-offs h_dx = c dx (N / 8)^q of ``ContactParams.cutoff_gap``, c dx = 0
    without a grid, when the radius fractions eps_dx apply; the reach of ``lubrication_reach``
    for particles of radius at most ``r_max``)."""
    tc = params.contact_time
    kn, etan = spring_dashpot(1.0, params.restitution_normal, tc)
    kt, etat = spring_dashpot(1.0 / _SEVEN_HALVES, params.restitution_tangential, tc)
    return np.array(
        [
            tc,
            params.restitution_normal,
            params.restitution_tangential,
            params.friction,
            params.viscosity,
            1.0 if params.lubrication else 0.0,
            params.eps_sigma,
            params.eps_pp_dx,
            params.eps_pw_dx,
            kn,
            etan,
            kt,
            etat,
            params.cutoff_cells_pp * params.grid_spacing,
            params.cutoff_cells_pw * params.grid_spacing,
            lubrication_reach(params, r_max),
            params.grid_spacing,
            params.cutoff_power_pp,
            params.cutoff_power_pw,
        ]
    )


@njit(cache=True)
def _tangential(
    kt: float,
    etat: float,
    cap: float,
    nx: float,
    ny: float,
    nz: float,
    dox: float,
    doy: float,
    doz: float,
    vtx: float,
    vty: float,
    vtz: float,
    vmx: float,
    vmy: float,
    vmz: float,
    h: float,
) -> tuple[float, float, float, float, float, float]:
    """Tangential force (23)-(25) and the new spring delta_t.

    delta_rot = old delta_t projected on the tangent plane of n (length kept);
    delta_trial = delta_rot + h u_t,mid;  F_t = -k_t delta_trial - eta_t u_t;
    if |F_t| > cap = mu_c |F_n|: F_t <- cap F_t / |F_t|, delta_t = delta_trial if it is no longer
    than delta_rot else delta_rot, then shortened to k_t |delta_t| <= cap (no loading in slip).
    Returns (F_t, delta_t)."""
    dn = dox * nx + doy * ny + doz * nz
    rx, ry, rz = dox - dn * nx, doy - dn * ny, doz - dn * nz
    old2 = dox * dox + doy * doy + doz * doz
    rot2 = rx * rx + ry * ry + rz * rz
    if rot2 > 0.0:
        s = math.sqrt(old2 / rot2)
        rx, ry, rz = rx * s, ry * s, rz * s
    # the mid-step tangential velocity is projected on the same plane
    vm = vmx * nx + vmy * ny + vmz * nz
    tx = rx + h * (vmx - vm * nx)
    ty = ry + h * (vmy - vm * ny)
    tz = rz + h * (vmz - vm * nz)
    fx = -kt * tx - etat * vtx
    fy = -kt * ty - etat * vty
    fz = -kt * tz - etat * vtz
    f2 = fx * fx + fy * fy + fz * fz
    if f2 <= cap * cap:
        return fx, fy, fz, tx, ty, tz
    s = cap / math.sqrt(f2)
    fx, fy, fz = fx * s, fy * s, fz * s
    if tx * tx + ty * ty + tz * tz > old2:
        tx, ty, tz = rx, ry, rz
    d = kt * math.sqrt(tx * tx + ty * ty + tz * tz)
    if d > cap:
        s = cap / d
        tx, ty, tz = tx * s, ty * s, tz * s
    return fx, fy, fz, tx, ty, tz


@njit(cache=True)
def _min_image(d: float, length: float, periodic: bool) -> float:
    if periodic:
        return d - length * math.floor(d / length + 0.5)
    return d


@njit(cache=True)
def _pair(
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
    prm: np.ndarray,
    h: float,
    dox: float,
    doy: float,
    doz: float,
) -> tuple[float, float, float, float, float, float, float, float, float]:
    """Force of particle b on particle a (a < b), eqs (17)-(25).

    n = (x_b - x_a) / |x_b - x_a| (minimum image), gap h = |x_b - x_a| - R_a - R_b,
    contact-point relative velocity u_ab = u_a - u_b + (R_a w_a + R_b w_b) x n, u_n = u_ab . n;
    contact (h < 0): F = -(k_n delta_n + eta_n u_n) n + F_t (20), (23);
    else lubrication (17), (18') with eps = 2 h / (R_a + R_b), beta = min / max radius and the
    prefactor 6 pi mu max(R_a, R_b) (equal and opposite on b).
    Returns (F on a, c = n x F_t (torque on a: R_a c, on b: R_b c), new delta_t)."""
    z = 0.0
    sinv = minv[a] + minv[b]
    if sinv == 0.0:
        return z, z, z, z, z, z, z, z, z
    ra, rb = radius[a], radius[b]
    rm = 0.5 * (ra + rb)
    eps_dx = _cutoff(prm[7], prm[13], prm[17], prm[16], rm)
    lub = prm[5] > 0.0
    reach = ra + rb + (eps_dx * rm if lub else 0.0)
    dx = _min_image(x[b, 0] - x[a, 0], lengths[0], periodic[0])
    dy = _min_image(x[b, 1] - x[a, 1], lengths[1], periodic[1])
    dz = _min_image(x[b, 2] - x[a, 2], lengths[2], periodic[2])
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
    un = vx * nx + vy * ny + vz * nz
    if gap >= 0.0:
        a1 = max(ra, rb)
        c = lubrication_factor(gap / rm, prm[6], eps_dx, False, min(ra, rb) / a1)
        c *= -6.0 * math.pi * prm[4] * a1 * un
        return c * nx, c * ny, c * nz, z, z, z, z, z, z
    me = 1.0 / sinv
    kn, etan, kt, etat = me * prm[9], me * prm[10], me * prm[11], me * prm[12]
    fn = -kn * gap + etan * un
    # mid-step contact-point velocity, for the spring increment
    ox = ra * wm[a, 0] + rb * wm[b, 0]
    oy = ra * wm[a, 1] + rb * wm[b, 1]
    oz = ra * wm[a, 2] + rb * wm[b, 2]
    mx = um[a, 0] - um[b, 0] + oy * nz - oz * ny
    my = um[a, 1] - um[b, 1] + oz * nx - ox * nz
    mz = um[a, 2] - um[b, 2] + ox * ny - oy * nx
    ftx, fty, ftz, tx, ty, tz = _tangential(
        kt, etat, prm[3] * abs(fn), nx, ny, nz, dox, doy, doz,
        vx - un * nx, vy - un * ny, vz - un * nz, mx, my, mz, h,
    )  # fmt: skip
    cx = ny * ftz - nz * fty
    cy = nz * ftx - nx * ftz
    cz = nx * fty - ny * ftx
    return -fn * nx + ftx, -fn * ny + fty, -fn * nz + ftz, cx, cy, cz, tx, ty, tz


@njit(cache=True)
def _wall_gap(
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
def _wall(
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
    prm: np.ndarray,
    h: float,
    dox: float,
    doy: float,
    doz: float,
) -> tuple[float, float, float, float, float, float, float, float, float]:
    """Force of wall object k on particle i, eqs (17), (19)-(25) with m_e = m_i (22).

    n from the particle to the wall, u_iw = u_i + R_i w_i x n, u_n = u_iw . n;
    contact: F = -(k_n delta_n + eta_n u_n) n + F_t; else lubrication (17), (19), eps = h / R_i,
    with the concave pipe's kappa (``pipe_curvature``) in the singular term.
    Returns (F, c = n x F_t (torque R_i c), new delta_t)."""
    z = 0.0
    if minv[i] == 0.0:
        return z, z, z, z, z, z, z, z, z
    ri = radius[i]
    gap, nx, ny, nz = _wall_gap(i, k, x, radius, walls, pipe)
    lub = prm[5] > 0.0
    eps_dx = _cutoff(prm[8], prm[14], prm[18], prm[16], ri)
    if gap >= (eps_dx * ri if lub else 0.0):
        return z, z, z, z, z, z, z, z, z
    vx = u[i, 0] + ri * (w[i, 1] * nz - w[i, 2] * ny)
    vy = u[i, 1] + ri * (w[i, 2] * nx - w[i, 0] * nz)
    vz = u[i, 2] + ri * (w[i, 0] * ny - w[i, 1] * nx)
    un = vx * nx + vy * ny + vz * nz
    if gap >= 0.0:
        kappa = 1.0 if k < walls.shape[0] else pipe_curvature(ri, pipe[0])
        c = lubrication_factor(gap / ri, prm[6], eps_dx, True, kappa)
        c *= -6.0 * math.pi * prm[4] * ri * un
        return c * nx, c * ny, c * nz, z, z, z, z, z, z
    me = 1.0 / minv[i]
    kn, etan, kt, etat = me * prm[9], me * prm[10], me * prm[11], me * prm[12]
    fn = -kn * gap + etan * un
    mx = um[i, 0] + ri * (wm[i, 1] * nz - wm[i, 2] * ny)
    my = um[i, 1] + ri * (wm[i, 2] * nx - wm[i, 0] * nz)
    mz = um[i, 2] + ri * (wm[i, 0] * ny - wm[i, 1] * nx)
    ftx, fty, ftz, tx, ty, tz = _tangential(
        kt, etat, prm[3] * abs(fn), nx, ny, nz, dox, doy, doz,
        vx - un * nx, vy - un * ny, vz - un * nz, mx, my, mz, h,
    )  # fmt: skip
    cx = ny * ftz - nz * fty
    cy = nz * ftx - nx * ftz
    cz = nx * fty - ny * ftx
    return -fn * nx + ftx, -fn * ny + fty, -fn * nz + ftz, cx, cy, cz, tx, ty, tz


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
    prm: np.ndarray,
    h: float,
    force: np.ndarray,
    torque: np.ndarray,
) -> None:
    """F_i = sum_j (F_n + F_t + dF_lub)_ij + walls,  T_i = sum_j R_i (n_ij x F_t,ij)  (26)-(29).

    Each particle sums over its own neighbour list (no scatter, no race); a pair is always
    evaluated with the lower index first, so both particles get bit-identical opposite forces
    and identical copies of the pair's delta_t (stored in the orientation of the lower index)."""
    n = x.shape[0]
    n_obj = wall_disp.shape[1]
    for i in prange(n):
        fx = fy = fz = 0.0
        tx = ty = tz = 0.0
        ri = radius[i]
        for s in range(nb_count[i]):
            j = np.int64(nb_index[i, s])
            a = min(np.int64(i), j)
            b = max(np.int64(i), j)
            sg = 1.0 if a == i else -1.0
            r = _pair(a, b, x, u, w, um, wm, radius, minv, lengths, periodic, prm, h,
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
        for k in range(n_obj):
            r = _wall(i, k, x, u, w, um, wm, radius, minv, walls, pipe, prm, h,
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


@njit(cache=True)
def _cell_coord(xa: float, length: float, nc: int) -> int:
    c = int(math.floor(xa / length * nc))
    return min(max(c, 0), nc - 1)


@njit(parallel=True, cache=True)
def build_neighbours(
    x: np.ndarray,
    radius: np.ndarray,
    lengths: np.ndarray,
    periodic: np.ndarray,
    ncell: np.ndarray,
    reach_pp: float,
    skin: float,
    cell_of: np.ndarray,
    cell_start: np.ndarray,
    cell_order: np.ndarray,
    nb_index: np.ndarray,
    nb_count: np.ndarray,
    nb_need: np.ndarray,
) -> bool:
    """Verlet lists from a cell list (linear time): j is a neighbour of i when
    |x_j - x_i| < R_i + R_j + reach_pp + skin (minimum image along periodic axes; reach_pp of
    ``lubrication_reach``); cells
    are at least the largest such distance wide. Counting sort of the particles into cells, then
    each particle scans the 27 (fewer for small periodic axes) cells around its own.
    Returns False (and the needed lengths in nb_need) when a list does not fit nb_index."""
    n = x.shape[0]
    nx, ny, nz = ncell[0], ncell[1], ncell[2]
    cell_start[:] = 0
    for i in range(n):
        c = (_cell_coord(x[i, 0], lengths[0], nx) * ny + _cell_coord(x[i, 1], lengths[1], ny)) * nz
        c += _cell_coord(x[i, 2], lengths[2], nz)
        cell_of[i] = c
        cell_start[c + 1] += 1
    for c in range(nx * ny * nz):
        cell_start[c + 1] += cell_start[c]
    for i in range(n):
        c = cell_of[i]
        cell_order[cell_start[c]] = i
        cell_start[c] += 1
    for c in range(nx * ny * nz, 0, -1):
        cell_start[c] = cell_start[c - 1]
    cell_start[0] = 0
    cap = nb_index.shape[1]
    for i in prange(n):
        c = cell_of[i]
        ci, cj, ck = c // (ny * nz), (c // nz) % ny, c % nz
        cnt = 0
        ri = radius[i]
        for oi in range(-1, 2):
            ii = ci + oi
            if periodic[0]:
                if nx < 3 and (oi == 1 or (nx == 1 and oi == -1)):
                    continue
                ii = ii % nx
            elif ii < 0 or ii >= nx:
                continue
            for oj in range(-1, 2):
                jj = cj + oj
                if periodic[1]:
                    if ny < 3 and (oj == 1 or (ny == 1 and oj == -1)):
                        continue
                    jj = jj % ny
                elif jj < 0 or jj >= ny:
                    continue
                for ok in range(-1, 2):
                    kk = ck + ok
                    if periodic[2]:
                        if nz < 3 and (ok == 1 or (nz == 1 and ok == -1)):
                            continue
                        kk = kk % nz
                    elif kk < 0 or kk >= nz:
                        continue
                    cc = (ii * ny + jj) * nz + kk
                    for p in range(cell_start[cc], cell_start[cc + 1]):
                        j = cell_order[p]
                        if j == i:
                            continue
                        rj = radius[j]
                        cut = ri + rj + reach_pp + skin
                        dx = _min_image(x[j, 0] - x[i, 0], lengths[0], periodic[0])
                        dy = _min_image(x[j, 1] - x[i, 1], lengths[1], periodic[1])
                        dz = _min_image(x[j, 2] - x[i, 2], lengths[2], periodic[2])
                        if dx * dx + dy * dy + dz * dz < cut * cut:
                            if cnt < cap:
                                nb_index[i, cnt] = j
                            cnt += 1
        nb_need[i] = cnt
        nb_count[i] = min(cnt, cap)
    ok = True
    for i in range(n):
        if nb_need[i] > cap:
            ok = False
    return ok


@njit(parallel=True, cache=True)
def _carry_history(
    old_index: np.ndarray,
    old_count: np.ndarray,
    old_disp: np.ndarray,
    nb_index: np.ndarray,
    nb_count: np.ndarray,
    nb_disp: np.ndarray,
) -> None:
    """Moves each contact's delta_t from its slot in the old list to the new list."""
    for i in prange(nb_index.shape[0]):
        for s in range(nb_count[i]):
            nb_disp[i, s, 0] = nb_disp[i, s, 1] = nb_disp[i, s, 2] = 0.0
        for s in range(old_count[i]):
            d = old_disp[i, s]
            if d[0] == 0.0 and d[1] == 0.0 and d[2] == 0.0:
                continue
            j = old_index[i, s]
            for t in range(nb_count[i]):
                if nb_index[i, t] == j:
                    nb_disp[i, t, 0], nb_disp[i, t, 1], nb_disp[i, t, 2] = d[0], d[1], d[2]
                    break


@njit(cache=True)
def _wrap(x: np.ndarray, i: int, lengths: np.ndarray, periodic: np.ndarray) -> None:
    for a in range(3):
        if periodic[a]:
            x[i, a] -= lengths[a] * math.floor(x[i, a] / lengths[a])


@njit(cache=True)
def _predict(
    i: int,
    x: np.ndarray,
    u: np.ndarray,
    w: np.ndarray,
    dv: np.ndarray,
    dw: np.ndarray,
    force: np.ndarray,
    torque: np.ndarray,
    minv: np.ndarray,
    iinv: np.ndarray,
    h: float,
    xp: np.ndarray,
    up: np.ndarray,
    wp: np.ndarray,
    um: np.ndarray,
    wm: np.ndarray,
    x_ref: np.ndarray,
    lengths: np.ndarray,
    periodic: np.ndarray,
    lim2: float,
    moved: np.ndarray,
) -> None:
    """Predictor of particle i: u* = u + du + h F / m, x* = x + h (u + u*) / 2 (wrapped); flags
    a move of more than skin / 2 since the last list build."""
    d2 = 0.0
    for a in range(3):
        up[i, a] = u[i, a] + dv[i, a] + h * force[i, a] * minv[i]
        wp[i, a] = w[i, a] + dw[i, a] + h * torque[i, a] * iinv[i]
        um[i, a] = 0.5 * (u[i, a] + up[i, a])
        wm[i, a] = 0.5 * (w[i, a] + wp[i, a])
        xp[i, a] = x[i, a] + h * um[i, a] * (minv[i] > 0.0)
    _wrap(xp, i, lengths, periodic)
    for a in range(3):
        d = _min_image(xp[i, a] - x_ref[i, a], lengths[a], periodic[a])
        d2 += d * d
    moved[i] = d2 > lim2


@njit(parallel=True, cache=True)
def _correct_and_predict(
    x: np.ndarray,
    u: np.ndarray,
    w: np.ndarray,
    dv: np.ndarray,
    dw: np.ndarray,
    force: np.ndarray,
    torque: np.ndarray,
    scratch: np.ndarray,
    minv: np.ndarray,
    iinv: np.ndarray,
    h: float,
    x_ref: np.ndarray,
    lengths: np.ndarray,
    periodic: np.ndarray,
    lim2: float,
    moved: np.ndarray,
    correct: bool,
    predict: bool,
) -> None:
    """Corrector (34)-(36) of the sub-step just evaluated (F^q in scratch[5], T^q in scratch[6]):
    u^q = u^{q-1} + du + (h/2)(F^q + F^{q-1})/m,  x^q = x^{q-1} + (h/2)(u^q + u^{q-1}),
    w^q likewise with T / I; then F^{q-1} <- F^q and the predictor of the next sub-step."""
    xp, up, wp, um, wm, fnew, tnew = (scratch[0], scratch[1], scratch[2], scratch[3], scratch[4],
                                      scratch[5], scratch[6])  # fmt: skip
    for i in prange(x.shape[0]):
        if correct:
            for a in range(3):
                un = u[i, a] + dv[i, a] + 0.5 * h * (fnew[i, a] + force[i, a]) * minv[i]
                x[i, a] += 0.5 * h * (u[i, a] + un) * (minv[i] > 0.0)
                u[i, a] = un
                w[i, a] += dw[i, a] + 0.5 * h * (tnew[i, a] + torque[i, a]) * iinv[i]
                force[i, a] = fnew[i, a]
                torque[i, a] = tnew[i, a]
            _wrap(x, i, lengths, periodic)
        if predict:
            _predict(i, x, u, w, dv, dw, force, torque, minv, iinv, h, xp, up, wp, um, wm, x_ref,
                     lengths, periodic, lim2, moved)  # fmt: skip


@njit(cache=True)
def _substeps(
    x: np.ndarray,
    u: np.ndarray,
    w: np.ndarray,
    radius: np.ndarray,
    minv: np.ndarray,
    iinv: np.ndarray,
    dv: np.ndarray,
    dw: np.ndarray,
    force: np.ndarray,
    torque: np.ndarray,
    scratch: np.ndarray,
    moved: np.ndarray,
    nb_index: np.ndarray,
    nb_count: np.ndarray,
    nb_disp: np.ndarray,
    old_index: np.ndarray,
    old_count: np.ndarray,
    old_disp: np.ndarray,
    nb_need: np.ndarray,
    wall_disp: np.ndarray,
    x_ref: np.ndarray,
    cell_of: np.ndarray,
    cell_start: np.ndarray,
    cell_order: np.ndarray,
    ncell: np.ndarray,
    lengths: np.ndarray,
    periodic: np.ndarray,
    walls: np.ndarray,
    pipe: np.ndarray,
    prm: np.ndarray,
    h: float,
    n_sub: int,
    skin: float,
    pairs: bool,
    rebuild: bool,
) -> int:
    """n_sub sub-steps of (34)-(36) (predictor-corrector, see the module docstring).

    dv, dw: per-sub-step fluid increments (zero for fixed particles, minv = iinv = 0 for them);
    force, torque: in: F^{q-1}, out: F^q of the last sub-step. The Verlet lists are rebuilt when a
    particle has moved more than skin/2 since the last build. Returns the number of sub-steps
    done: fewer than n_sub when a rebuilt list overflowed (grow the buffers and call again)."""
    n = x.shape[0]
    xp = scratch[0]
    up = scratch[1]
    wp = scratch[2]
    um = scratch[3]
    wm = scratch[4]
    fnew = scratch[5]
    tnew = scratch[6]
    lim2 = 0.25 * skin * skin
    _correct_and_predict(x, u, w, dv, dw, force, torque, scratch, minv, iinv, h, x_ref, lengths,
                         periodic, lim2, moved, False, True)  # fmt: skip
    for q in range(n_sub):
        if pairs:
            if not rebuild:
                for i in range(n):
                    if moved[i]:
                        rebuild = True
                        break
            if rebuild:
                old_index[:, :] = nb_index
                old_count[:] = nb_count
                old_disp[:, :, :] = nb_disp
                if not build_neighbours(xp, radius, lengths, periodic, ncell, prm[15],
                                        skin, cell_of, cell_start, cell_order, nb_index,
                                        nb_count, nb_need):  # fmt: skip
                    nb_index[:, :] = old_index
                    nb_count[:] = old_count
                    nb_disp[:, :, :] = old_disp
                    return q
                _carry_history(old_index, old_count, old_disp, nb_index, nb_count, nb_disp)
                x_ref[:, :] = xp
                rebuild = False
        compute_forces(xp, up, wp, um, wm, radius, minv, nb_index, nb_count, nb_disp, wall_disp,
                       lengths, periodic, walls, pipe, prm, h, fnew, tnew)  # fmt: skip
        _correct_and_predict(x, u, w, dv, dw, force, torque, scratch, minv, iinv, h, x_ref,
                             lengths, periodic, lim2, moved, True, q < n_sub - 1)  # fmt: skip
    return n_sub


@njit(parallel=True, cache=True)
def _elastic_energy(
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
    prm: np.ndarray,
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
                d = _min_image(x[j, a] - x[i, a], lengths[a], periodic[a])
                d2 += d * d
            gap = math.sqrt(d2) - radius[i] - radius[j]
            if gap < 0.0:
                kn, kt = prm[9] / sinv, prm[11] / sinv
                t2 = nb_disp[i, s, 0] ** 2 + nb_disp[i, s, 1] ** 2 + nb_disp[i, s, 2] ** 2
                ei += 0.5 * (kn * gap * gap + kt * t2)
        if minv[i] > 0.0:
            for k in range(wall_disp.shape[1]):
                gap = _wall_gap(i, k, x, radius, walls, pipe)[0]
                if gap < 0.0:
                    kn, kt = prm[9] / minv[i], prm[11] / minv[i]
                    t2 = wall_disp[i, k, 0] ** 2 + wall_disp[i, k, 1] ** 2 + wall_disp[i, k, 2] ** 2
                    ei += 0.5 * (kn * gap * gap + kt * t2)
        e += ei
    return e


@njit(parallel=True, cache=True)
def _max_overlaps(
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
                d = _min_image(x[j, a] - x[i, a], lengths[a], periodic[a])
                d2 += d * d
            ov = radius[i] + radius[j] - math.sqrt(d2)
            best = max(best, ov / (2.0 * min(radius[i], radius[j])))
        out[i, 0] = best
        best = 0.0
        for k in range(n_obj):
            best = max(best, -_wall_gap(i, k, x, radius, walls, pipe)[0] / (2.0 * radius[i]))
        out[i, 1] = best


class ContactState:
    """Contact memory and neighbour-search buffers, allocated once and grown only when needed.

    Per particle i: its Verlet list ``nb_index[i, :nb_count[i]]`` and, per list slot, the pair's
    tangential spring ``nb_disp`` (3,) (zero when not in contact; in the orientation of the lower
    particle index, identical in both particles' lists); ``wall_disp`` (n, n_walls, 3) the springs
    against the plane walls and the pipe; ``ref_position`` the positions at the last list build.
    ``force`` / ``torque`` (n, 3): the contact + lubrication force and torque on each particle at
    the last sub-step (N, N m); they are also the F^{q-1} of the next sub-step's Crank-Nicolson
    average, so they belong to a checkpoint (``to_arrays`` / ``from_arrays``).
    """

    _SAVED = ("force", "torque", "nb_index", "nb_count", "nb_disp", "wall_disp", "ref_position")

    def __init__(self, skin_fraction: float = 0.1, capacity: int = 16) -> None:
        self.skin_fraction = float(skin_fraction)
        self.skin = 0.0
        self.valid = False
        self.rebuilds = 0
        self._allocate(0, int(capacity), 0)

    def _allocate(self, n: int, capacity: int, n_obj: int) -> None:
        self.n = n
        self.force = np.zeros((n, 3))
        self.torque = np.zeros((n, 3))
        self.nb_index = np.zeros((n, capacity), dtype=np.int32)
        self.nb_count = np.zeros(n, dtype=np.int32)
        self.nb_disp = np.zeros((n, capacity, 3))
        self.wall_disp = np.zeros((n, n_obj, 3))
        self.ref_position = np.zeros((n, 3))
        self._scratch(n, capacity)
        self.valid = False

    def _list_scratch(self, n: int, capacity: int) -> None:
        self.old_index = np.zeros((n, capacity), dtype=np.int32)
        self.old_count = np.zeros(n, dtype=np.int32)
        self.old_disp = np.zeros((n, capacity, 3))
        self.nb_need = np.zeros(n, dtype=np.int32)

    def _scratch(self, n: int, capacity: int) -> None:
        self._list_scratch(n, capacity)
        self.scratch = np.zeros((7, n, 3))
        self.moved = np.zeros(n, dtype=np.bool_)
        self.cell_of = np.zeros(n, dtype=np.int64)
        self.cell_order = np.zeros(n, dtype=np.int64)
        self.cell_start = np.zeros(2, dtype=np.int64)
        self.minv = np.zeros(n)
        self.iinv = np.zeros(n)
        self.dv = np.zeros((n, 3))
        self.dw = np.zeros((n, 3))

    @property
    def capacity(self) -> int:
        """Length of each particle's neighbour-list buffer."""
        return self.nb_index.shape[1]

    def grow(self, capacity: int) -> None:
        """Longer neighbour lists, keeping the current lists and their contact history."""
        n, old = self.nb_index.shape
        index, disp = self.nb_index, self.nb_disp
        self.nb_index = np.zeros((n, capacity), dtype=np.int32)
        self.nb_disp = np.zeros((n, capacity, 3))
        self.nb_index[:, :old] = index
        self.nb_disp[:, :old] = disp
        self._list_scratch(n, capacity)

    def prepare(self, particles: Particles, geometry: Geometry, params: ContactParams) -> None:
        """Sizes the buffers for these particles and this geometry (keeps the history when the
        sizes match), and lays out the cell grid: cells at least as wide as the largest
        neighbour distance 2 R_max + (lubrication reach) + skin."""
        n = len(particles)
        n_obj = geometry.n_walls
        if n != self.n or self.wall_disp.shape[1] != n_obj:
            self._allocate(n, self.capacity, n_obj)
        r_max = float(particles.radius.max()) if n else 0.0
        skin = self.skin_fraction * 2.0 * r_max
        if skin != self.skin:
            self.skin = skin
            self.valid = False
        reach = 2.0 * r_max + lubrication_reach(params, r_max) + skin
        ncell = np.maximum(1, np.floor(geometry.lengths / max(reach, 1e-300))).astype(np.int64)
        for a in range(3):
            if geometry.periodic[a] and n > 1 and geometry.lengths[a] < 2.0 * reach:
                raise ValueError(
                    f"periodic length {geometry.lengths[a]:.3g} m along axis {a} is shorter than "
                    f"twice the neighbour distance {reach:.3g} m"
                )
        self.ncell = ncell
        if self.cell_start.shape[0] != int(np.prod(ncell)) + 1:
            self.cell_start = np.zeros(int(np.prod(ncell)) + 1, dtype=np.int64)
        free = ~particles.fixed
        self.minv[:] = np.where(free, 1.0 / np.where(free, particles.mass, 1.0), 0.0)
        self.iinv[:] = np.where(free, 1.0 / np.where(free, particles.inertia, 1.0), 0.0)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The state as plain numpy arrays (a checkpoint)."""
        d = {k: getattr(self, k).copy() for k in self._SAVED}
        d["meta"] = np.array([self.skin_fraction, self.skin, float(self.valid)])
        return d

    @classmethod
    def from_arrays(cls, d: dict[str, np.ndarray]) -> ContactState:
        """The state saved by ``to_arrays``."""
        meta = np.asarray(d["meta"], dtype=np.float64)
        index = np.asarray(d["nb_index"], dtype=np.int32)
        state = cls(skin_fraction=float(meta[0]), capacity=max(index.shape[1], 1))
        n, n_obj = index.shape[0], np.asarray(d["wall_disp"]).shape[1]
        state._allocate(n, max(index.shape[1], 1), n_obj)
        for k in cls._SAVED:
            getattr(state, k)[...] = np.asarray(d[k])
        state.skin = float(meta[1])
        state.valid = bool(meta[2])
        return state


def _pipe_array(geometry: Geometry) -> np.ndarray:
    return np.array([geometry.pipe_radius, geometry.pipe_centre_y, geometry.pipe_centre_z])


def _increments(
    particles: Particles, dv: np.ndarray | None, gravity_dv: np.ndarray | None
) -> np.ndarray:
    n = len(particles)
    total = np.zeros((n, 3)) if dv is None else np.array(dv, dtype=np.float64).reshape(n, 3)
    if gravity_dv is not None:
        total += np.asarray(gravity_dv, dtype=np.float64)
    total[particles.fixed] = 0.0
    return total


def advance(
    particles: Particles,
    state: ContactState,
    geometry: Geometry,
    params: ContactParams,
    dv_fluid: np.ndarray | None,
    dw_fluid: np.ndarray | None,
    dt_stage: float,
    n_sub: int,
    gravity_dv: np.ndarray | None = None,
) -> None:
    """Advances the particles in place over one RK stage of length ``dt_stage`` (= zeta_k dt) in
    ``n_sub`` sub-steps h = dt_stage / n_sub, eqs (34)-(36).

    ``dv_fluid`` / ``dw_fluid`` (n, 3): the velocity / angular-velocity increments over the whole
    stage from the fluid (coupling terms of (3), (4) and net weight), spread evenly over the
    sub-steps; ``gravity_dv`` ((3,) or (n, 3), optional): a further velocity increment over the
    stage (e.g. the net weight when the caller keeps it apart). Contact and lubrication forces
    enter with the Crank-Nicolson average of the module docstring; ``state.force`` and
    ``state.torque`` hold them at the end. Fixed particles neither move nor rotate (their force
    is still computed). Positions are wrapped along periodic axes. With ``params.enabled``
    false no contact work is done: the trapezoidal rule (34), (35) with constant increments sums
    in closed form to x += dt_stage (u + du / 2), u += du."""
    n = len(particles)
    if n == 0 or n_sub < 1:
        return
    dv = _increments(particles, dv_fluid, gravity_dv)
    dw = _increments(particles, dw_fluid, None)
    if not params.enabled:
        free = ~particles.fixed
        particles.position[free] += dt_stage * (particles.velocity[free] + 0.5 * dv[free])
        particles.velocity[free] += dv[free]
        particles.angular_velocity[free] += dw[free]
        lengths, periodic = geometry.lengths, geometry.periodic
        particles.position[:, periodic] = np.mod(particles.position[:, periodic], lengths[periodic])
        if state.force.shape[0] == n:
            state.force[:] = 0.0
            state.torque[:] = 0.0
        return
    state.prepare(particles, geometry, params)
    state.dv[:] = dv / n_sub
    state.dw[:] = dw / n_sub
    prm = kernel_parameters(params, float(particles.radius.max()))
    walls = geometry.wall_array()
    pipe = _pipe_array(geometry)
    pairs = n > 1
    with _threads_for(n):
        _run_substeps(particles, state, geometry, prm, walls, pipe, dt_stage / n_sub, n_sub, pairs)


@contextmanager
def _threads_for(n: int) -> Iterator[None]:
    """Runs the kernels on at most n / PARTICLES_PER_THREAD threads (at least one)."""
    threads = numba.get_num_threads()
    numba.set_num_threads(max(1, min(threads, n // PARTICLES_PER_THREAD)))
    try:
        yield
    finally:
        numba.set_num_threads(threads)


def _run_substeps(
    particles: Particles,
    state: ContactState,
    geometry: Geometry,
    prm: np.ndarray,
    walls: np.ndarray,
    pipe: np.ndarray,
    h: float,
    n_sub: int,
    pairs: bool,
) -> None:
    """Calls the compiled sub-step loop, growing the neighbour lists when they overflow."""
    done = 0
    while done < n_sub:
        rebuild = pairs and not state.valid
        step = _substeps(
            particles.position, particles.velocity, particles.angular_velocity, particles.radius,
            state.minv, state.iinv, state.dv, state.dw, state.force, state.torque, state.scratch,
            state.moved, state.nb_index, state.nb_count, state.nb_disp, state.old_index,
            state.old_count, state.old_disp, state.nb_need, state.wall_disp, state.ref_position,
            state.cell_of, state.cell_start, state.cell_order, state.ncell, geometry.lengths,
            geometry.periodic, walls, pipe, prm, h, n_sub - done, state.skin,
            pairs, rebuild,
        )  # fmt: skip
        if pairs:
            state.valid = True
        done += step
        if done < n_sub:
            state.grow(int(state.nb_need.max()) + 8)
            state.valid = False


def _ensure_neighbours(
    particles: Particles, state: ContactState, geometry: Geometry, params: ContactParams
) -> None:
    """A valid Verlet list for the current positions (rebuilt if the state has none)."""
    state.prepare(particles, geometry, params)
    if state.valid:
        return
    state.old_index[:] = state.nb_index
    state.old_count[:] = state.nb_count
    state.old_disp[:] = state.nb_disp
    while not build_neighbours(
        particles.position, particles.radius, geometry.lengths, geometry.periodic, state.ncell,
        lubrication_reach(params, float(particles.radius.max())), state.skin, state.cell_of,
        state.cell_start, state.cell_order, state.nb_index, state.nb_count, state.nb_need,
    ):  # fmt: skip
        state.grow(int(state.nb_need.max()) + 8)
    _carry_history(state.old_index, state.old_count, state.old_disp, state.nb_index,
                   state.nb_count, state.nb_disp)  # fmt: skip
    state.ref_position[:] = particles.position
    state.valid = True


def elastic_energy(
    particles: Particles, state: ContactState, geometry: Geometry, params: ContactParams
) -> float:
    """Energy stored in the contact springs, sum (k_n delta_n^2 + k_t |delta_t|^2) / 2 (J)."""
    if len(particles) == 0:
        return 0.0
    with _threads_for(len(particles)):
        _ensure_neighbours(particles, state, geometry, params)
        energy = _elastic_energy(
            particles.position, particles.radius, state.minv, state.nb_index, state.nb_count,
            state.nb_disp, state.wall_disp, geometry.lengths, geometry.periodic,
            geometry.wall_array(), _pipe_array(geometry),
            kernel_parameters(params, float(particles.radius.max())),
        )  # fmt: skip
    return float(energy)


def max_overlaps(
    particles: Particles, state: ContactState, geometry: Geometry, params: ContactParams
) -> tuple[float, float]:
    """(largest particle-particle overlap over the pair's smaller diameter, largest wall overlap
    over the particle's diameter) at the current positions."""
    n = len(particles)
    if n == 0:
        return 0.0, 0.0
    out = np.zeros((n, 2))
    with _threads_for(n):
        _ensure_neighbours(particles, state, geometry, params)
        _max_overlaps(particles.position, particles.radius, state.nb_index, state.nb_count,
                      geometry.lengths, geometry.periodic, geometry.wall_array(),
                      _pipe_array(geometry), geometry.n_walls, out)  # fmt: skip
    return float(out[:, 0].max()), float(out[:, 1].max())
