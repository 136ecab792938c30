"""The contact and lubrication force laws of method.md section 6, (17)-(25), for one pair or one
particle at a wall, and their parameters as a named record the kernels read.

``ContactLaw`` holds the numbers of ``ContactParams`` that the kernels need, per unit reduced mass
where the law scales with it: a Numba-compatible ``NamedTuple``, so a kernel reads ``law.kn``
instead of a magic index into a float array. ``contact_force`` and ``lubrication_force`` are the
one force law that both a pair (``forces.pair_force``) and a wall (``forces.wall_force``) use.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from numba import njit

from pipebed.engine.rigid import ContactParams

SEVEN_HALVES = 3.5
"""1 + 1/K^2 with K^2 = 2/5 (solid sphere), eq. (24)."""


class ContactLaw(NamedTuple):
    """The parameters of (17)-(25) for the kernels (``law_parameters``).

    ``kn``, ``etan``, ``kt``, ``etat``: k and eta of (21), (24), (25) per unit m_e (multiply by
    the pair's m_e); ``cdx_pp``, ``cdx_pw``: c dx of the grid cut-offs h_dx = c dx (N / 8)^q of
    ``ContactParams.cutoff_gap`` (0 without a grid, when the radius fractions ``eps_pp_dx``,
    ``eps_pw_dx`` apply), ``q_pp``, ``q_pw`` their powers; ``reach``: ``lubrication_reach`` for
    the largest particle (the extra neighbour distance)."""

    friction: float
    viscosity: float
    lubrication: bool
    eps_sigma: float
    eps_pp_dx: float
    eps_pw_dx: float
    kn: float
    etan: float
    kt: float
    etat: float
    cdx_pp: float
    cdx_pw: float
    reach: float
    dx: float
    q_pp: float
    q_pw: float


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


SWITCH_POWER = 3.0
"""p of the smooth switch-on of (17'): the grid resolves the gap as if it were
(h^p + h_dx^p)^(1/p) (docs/validation_bounce.md: p = 3 leaves 2-4 %, the sharp p = oo 8-12 %)."""
REACH = 3.0
"""The correction (17') acts below REACH h_dx (shifted there to zero: continuous)."""


@njit(cache=True)
def _lam(eps: float, wall: bool, shape: float) -> float:
    """lambda_pw (19) with kappa = ``shape`` for a wall, lambda_pp (18') with beta = ``shape``."""
    return lambda_pw(eps, shape) if wall else lambda_pp(eps, shape)


@njit(cache=True)
def _resolved(eps: float, eps_dx: float) -> float:
    """The gap the grid resolves, eq. (17'): (eps^p + eps_dx^p)^(1/p), p = ``SWITCH_POWER``."""
    return (eps**SWITCH_POWER + eps_dx**SWITCH_POWER) ** (1.0 / SWITCH_POWER)


@njit(cache=True)
def lubrication_factor(eps: float, eps_sigma: float, eps_dx: float, wall: bool, shape: float
                       ) -> float:  # fmt: skip
    """dF_lub / (-6 pi mu a u_n) of eq. (17'), the smooth switch-on of (17):

        [lambda(e) - lambda(e_dx(e))] - [lambda(e_r) - lambda(e_dx(e_r))]   for 0 <= eps < e_r,

    e = max(eps, eps_sigma), e_dx(e) = (e^3 + eps_dx^3)^(1/3) (``_resolved``: the resolved force
    is taken as the exact force at that wider gap; the sharp (17) is max(e, eps_dx)),
    e_r = ``REACH`` eps_dx (the second bracket makes it vanish there), zero otherwise and zero
    when eps_dx <= eps_sigma (a grid fine enough to resolve the gap down to the roughness needs
    no correction). For a wall lambda = lambda_pw (19) with kappa = ``shape``, eps = h / a; for a
    pair lambda = lambda_pp (18') with beta = ``shape`` = a_2 / a_1 <= 1,
    eps = 2 h / (a_1 + a_2), and a = a_1 the larger radius."""
    reach = REACH * eps_dx
    if eps < 0.0 or eps >= reach or eps_dx <= eps_sigma:
        return 0.0
    e = max(eps, eps_sigma)
    return (_lam(e, wall, shape) - _lam(_resolved(e, eps_dx), wall, shape)
            - _lam(reach, wall, shape) + _lam(_resolved(reach, eps_dx), wall, shape))


@njit(cache=True)
def lubrication_force(eps: float, eps_dx: float, wall: bool, shape: float, a: float, un: float,
                      law: ContactLaw) -> float:  # fmt: skip
    """dF_lub . n of eq. (17') for a normal approach velocity u_n = u_ab . n:
    -6 pi mu a u_n ``lubrication_factor``."""
    c = lubrication_factor(eps, law.eps_sigma, eps_dx, wall, shape)
    c *= -6.0 * math.pi * law.viscosity * a * un
    return c


@njit(cache=True)
def cutoff(fraction: float, cdx: float, q: float, dx: float, radius: float) -> float:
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
    lubrication: ``REACH`` times the grid cut-off h_pp,dx, or times eps_pp,dx r_max without a
    grid; zero with lubrication off (the extra neighbour distance)."""
    if not params.lubrication:
        return 0.0
    gap = params.cutoff_gap(False, r_max)
    return REACH * (gap if gap > 0.0 else params.eps_pp_dx * r_max)


SKIN_FRACTION = 0.1
"""The Verlet skin of the neighbour lists over the largest diameter."""


def neighbour_distance(params: ContactParams, r_max: float,
                       skin_fraction: float = SKIN_FRACTION) -> float:
    """The centre distance (m) within which two spheres of radius at most ``r_max`` enter each
    other's neighbour list: 2 R_max + ``lubrication_reach`` + the skin (2 R_max
    ``skin_fraction``); a periodic length must be at least twice this."""
    return 2.0 * r_max * (1.0 + skin_fraction) + lubrication_reach(params, r_max)


def law_parameters(params: ContactParams, r_max: float) -> ContactLaw:
    """The kernels' record of ``params`` for particles of radius at most ``r_max``."""
    tc = params.contact_time
    kn, etan = spring_dashpot(1.0, params.restitution_normal, tc)
    kt, etat = spring_dashpot(1.0 / SEVEN_HALVES, params.restitution_tangential, tc)
    return ContactLaw(
        friction=float(params.friction),
        viscosity=float(params.viscosity),
        lubrication=bool(params.lubrication),
        eps_sigma=float(params.eps_sigma),
        eps_pp_dx=float(params.eps_pp_dx),
        eps_pw_dx=float(params.eps_pw_dx),
        kn=kn,
        etan=etan,
        kt=kt,
        etat=etat,
        cdx_pp=float(params.cutoff_cells_pp * params.grid_spacing),
        cdx_pw=float(params.cutoff_cells_pw * params.grid_spacing),
        reach=float(lubrication_reach(params, r_max)),
        dx=float(params.grid_spacing),
        q_pp=float(params.cutoff_power_pp),
        q_pw=float(params.cutoff_power_pw),
    )


@njit(cache=True)
def tangential(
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
def contact_force(
    me: float,
    gap: float,
    nx: float,
    ny: float,
    nz: float,
    vx: float,
    vy: float,
    vz: float,
    mx: float,
    my: float,
    mz: float,
    law: ContactLaw,
    h: float,
    dox: float,
    doy: float,
    doz: float,
) -> tuple[float, float, float, float, float, float, float, float, float]:
    """Soft-sphere contact (20)-(25) at an overlap delta_n = -gap > 0 with reduced mass m_e (22):

    F = -(k_n delta_n + eta_n u_n) n + F_t, u_n = v . n, F_t of ``tangential`` with
    u_t = v - u_n n, the mid-step contact-point velocity m for the spring increment and the
    Coulomb cap mu_c |F_n| (23); n points from the particle to the other body, v is the
    contact-point velocity of the particle relative to it. Returns (F, c = n x F_t (the torque
    on a particle of radius R is R c), new delta_t)."""
    un = vx * nx + vy * ny + vz * nz
    kn, etan, kt, etat = me * law.kn, me * law.etan, me * law.kt, me * law.etat
    fn = -kn * gap + etan * un
    ftx, fty, ftz, tx, ty, tz = tangential(
        kt, etat, law.friction * abs(fn), nx, ny, nz, dox, doy, doz,
        vx - un * nx, vy - un * ny, vz - un * nz, mx, my, mz, h,
    )  # fmt: skip
    cx = ny * ftz - nz * fty
    cy = nz * ftx - nx * ftz
    cz = nx * fty - ny * ftx
    return -fn * nx + ftx, -fn * ny + fty, -fn * nz + ftz, cx, cy, cz, tx, ty, tz
