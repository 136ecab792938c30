"""Collisions and lubrication (method.md sections 6, 7; reference/validation.md, Collisions)."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from pipebed.engine.contacts import ContactState, advance, elastic_energy, lubrication_factor
from pipebed.engine.contacts.forces import (
    compute_forces,
    compute_forces_serial,
    wall_force,
    wall_reach_bound,
)
from pipebed.engine.contacts.laws import REACH, cutoff, law_parameters
from pipebed.engine.contacts.neighbours import build_neighbours, build_neighbours_serial
from pipebed.engine.placement import random_positions
from pipebed.engine.reference import squeeze_approach
from pipebed.engine.rigid import ContactParams, Geometry, Particles

ALPHA = np.array([32.0, 25.0, 45.0]) / 60.0
BETA = np.array([0.0, -17.0, -25.0]) / 60.0
ZETA = ALPHA + BETA
N_SUB = 50
DT = 1.0e-4
_SEVEN_HALVES = 3.5  # 1 + 1/K^2, K^2 = 2/5


def substeps(dt: float = DT) -> Iterator[float]:
    """Sub-step lengths of method.md section 7: stages zeta_k dt, 50 sub-steps each."""
    while True:
        for z in ZETA:
            for _ in range(N_SUB):
                yield z * dt / N_SUB


def dry(**kw: float) -> ContactParams:
    return ContactParams(fluid_dt=DT, lubrication=False, **kw)


def collide(
    p: Particles, geometry: Geometry, params: ContactParams, probe: int = 0
) -> tuple[float, ContactState]:
    """Advances sub-step by sub-step (one ``advance`` call each, the same arithmetic as a call
    with 50 sub-steps) until the contact force on ``probe`` has come and gone; returns its
    duration (sum of the sub-steps with a nonzero force)."""
    state = ContactState()
    duration, started = 0.0, False
    for k, h in enumerate(substeps()):
        advance(p, state, geometry, params, None, None, h, 1)
        touching = bool(np.any(state.force[probe] != 0.0))
        if touching:
            duration += h
            started = True
        elif started:
            return duration, state
        assert k < 200_000, "no collision"
    raise AssertionError


def wall_box() -> Geometry:
    return Geometry.box([0.01, 0.01, 0.01], ["z-"])


def sphere_above_wall(v: np.ndarray, radius: float = 5e-4, gap: float = 1e-7) -> Particles:
    return Particles.create([[0.005, 0.005, radius + gap]], radius, 2500.0, velocity=[v])


def normal_impulse_per_mass(v0: float, params: ContactParams) -> float:
    """The analytic |F_n| impulse over the dry linear spring-dashpot contact, per unit m_e:
    delta = v0 / omega_d exp(-gamma t) sin(omega_d t), f / m_e = omega_0^2 delta + 2 gamma delta'
    on 0 <= t <= T_c (omega_d = pi / T_c, gamma = -ln e_n / T_c), integrated by quadrature."""
    tc = params.contact_time
    gamma = -math.log(params.restitution_normal) / tc
    wd = math.pi / tc
    t = np.linspace(0.0, tc, 200_001)
    delta = v0 / wd * np.exp(-gamma * t) * np.sin(wd * t)
    ddelta = v0 * np.exp(-gamma * t) * (np.cos(wd * t) - gamma / wd * np.sin(wd * t))
    f = (wd**2 + gamma**2) * delta + 2.0 * gamma * ddelta
    return float(np.trapezoid(np.abs(f), t))


@pytest.mark.parametrize("e_n", [0.97, 0.5])
@pytest.mark.parametrize("speed", [0.01, 0.1, 1.0])
def test_dry_normal_impact_on_wall(speed: float, e_n: float) -> None:
    params = dry(restitution_normal=e_n)
    p = sphere_above_wall(np.array([0.0, 0.0, -speed]), gap=0.5 * speed * DT / N_SUB)
    duration, _ = collide(p, wall_box(), params)
    assert abs(p.velocity[0, 2] / speed - e_n) < 1e-3
    assert abs(duration / params.contact_time - 1.0) < 0.05
    assert np.allclose(p.angular_velocity, 0.0)


def test_stage_calls_equal_sub_step_calls() -> None:
    """One call with 50 sub-steps per stage is the same arithmetic as 50 calls of one."""
    params = dry()
    runs = []
    for per_stage in (True, False):
        p = sphere_above_wall(np.array([0.05, 0.0, -0.1]))
        state = ContactState()
        for _ in range(12):
            for z in ZETA:
                if per_stage:
                    advance(p, state, wall_box(), params, None, None, z * DT, N_SUB)
                else:
                    for _ in range(N_SUB):
                        advance(p, state, wall_box(), params, None, None, z * DT / N_SUB, 1)
        runs.append(np.concatenate([p.position[0], p.velocity[0], p.angular_velocity[0]]))
    assert runs[0][5] > 0.0  # it bounced
    assert np.allclose(runs[0], runs[1], rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("speed", [0.02, 0.2, 2.0])
def test_dry_normal_impact_unequal_spheres(speed: float) -> None:
    """A 1 mm glass sphere meets a 0.5 mm steel sphere head-on (mass ratio 2.5)."""
    params = dry()
    r1, r2 = 5e-4, 2.5e-4
    gap = 0.5 * speed * DT / N_SUB
    x = [[0.004, 0.005, 0.005], [0.004 + r1 + r2 + gap, 0.005, 0.005]]
    p = Particles.create(x, [r1, r2], [2500.0, 8000.0], velocity=[[0.3 * speed, 0, 0],
                                                                    [-0.7 * speed, 0, 0]])
    momentum = p.mass @ p.velocity
    duration, _ = collide(p, Geometry.periodic([0.01, 0.01, 0.01]), params)
    relative = p.velocity[1, 0] - p.velocity[0, 0]
    assert abs(relative / speed - params.restitution_normal) < 1e-3
    assert abs(duration / params.contact_time - 1.0) < 0.05
    assert np.allclose(p.mass @ p.velocity, momentum, rtol=0.0, atol=1e-12 * np.abs(momentum).max())


def test_fixed_sphere_is_an_obstacle() -> None:
    params = dry()
    r = 5e-4
    x = [[0.005, 0.005, 0.005], [0.005, 0.005, 0.005 + 2 * r + 1e-7]]
    p = Particles.create(x, r, 2500.0, velocity=[[0, 0, 0], [0, 0, -0.1]], fixed=[True, False])
    seen = []
    state = ContactState()
    for h, _ in zip(substeps(), range(3000), strict=False):
        advance(p, state, Geometry.periodic([0.01, 0.01, 0.01]), params, None, None, h, 1)
        seen.append(state.force[0, 2])
    assert p.velocity[1, 2] / 0.1 == pytest.approx(params.restitution_normal, abs=1e-3)
    assert np.all(p.position[0] == x[0]) and np.all(p.velocity[0] == 0.0)
    assert min(seen) < 0.0  # the fixed sphere's contact force is measured (pushed down)


@pytest.mark.parametrize("ratio", [3.0, 6.0])
def test_oblique_impact_gross_sliding(ratio: float) -> None:
    """Gross sliding throughout: the friction impulse is mu_c times the |F_n| impulse, the
    contact-point velocity falls by (1 + 1/K^2) = 7/2 times the centre's change."""
    params = dry()
    vn = 0.1
    p = sphere_above_wall(np.array([ratio * vn, 0.0, -vn]))
    collide(p, wall_box(), params)
    m, r, inertia = p.mass[0], p.radius[0], p.inertia[0]
    jn = m * normal_impulse_per_mass(vn, params)
    dvt = -params.friction * jn / m
    assert abs((p.velocity[0, 0] - ratio * vn) / dvt - 1.0) < 0.02
    assert abs(p.angular_velocity[0, 1] / (r * params.friction * jn / inertia) - 1.0) < 0.02
    slip = p.velocity[0, 0] - r * p.angular_velocity[0, 1]
    assert abs((slip - ratio * vn) / (_SEVEN_HALVES * dvt) - 1.0) < 0.02
    assert abs(p.velocity[0, 1]) < 1e-12



@pytest.mark.parametrize("e_t", [0.34, 0.8])
def test_oblique_impact_sticking(e_t: float) -> None:
    """Sticking throughout (large mu_c): the tangential spring-dashpot of (23)-(25), with the
    same period as the normal one, reverses the contact-point velocity: c_out = -e_t c_in."""
    params = dry(friction=100.0, restitution_tangential=e_t)
    vt, vn = 0.02, 0.1
    p = sphere_above_wall(np.array([vt, 0.0, -vn]))
    collide(p, wall_box(), params)
    m, r, inertia = p.mass[0], p.radius[0], p.inertia[0]
    slip = p.velocity[0, 0] - r * p.angular_velocity[0, 1]
    assert abs(slip / vt + e_t) < 0.02
    dvt = -(1.0 + e_t) * vt / _SEVEN_HALVES
    assert abs((p.velocity[0, 0] - vt) / dvt - 1.0) < 0.02
    assert abs(p.angular_velocity[0, 1] / (-r * m * dvt / inertia) - 1.0) < 0.02


def test_dry_gas_never_gains_energy() -> None:
    """500 spheres (two sizes) in a closed box, e_n = 0.9, friction: kinetic + elastic energy
    never rises from one RK stage to the next, and collisions do dissipate it."""
    size = [9.0e-3, 9.0e-3, 9.0e-3]
    geometry = Geometry.box(size, ["x-", "x+", "y-", "y+", "z-", "z+"])
    pos, species = random_positions(geometry, [1e-3, 5e-4], [250, 250], seed=3)
    rng = np.random.default_rng(4)
    p = Particles.create(pos, np.array([5e-4, 2.5e-4])[species], 2500.0, species=species,
                         velocity=rng.normal(0.0, 0.1, (500, 3)),
                         angular_velocity=rng.normal(0.0, 100.0, (500, 3)))  # fmt: skip
    params = dry(restitution_normal=0.9)
    state = ContactState()
    energy = [p.kinetic_energy() + elastic_energy(p, state, geometry, params)]
    for _ in range(40):
        for z in ZETA:
            advance(p, state, geometry, params, None, None, z * DT, N_SUB)
            energy.append(p.kinetic_energy() + elastic_energy(p, state, geometry, params))
    energy = np.array(energy)
    assert np.all(np.diff(energy) <= 1e-9 * energy[0])
    assert energy[-1] < 0.97 * energy[0]
    assert np.all(p.position > 0.0) and np.all(p.position < size[0])


def jeffrey_onishi(xi: float, beta: float) -> float:
    """g_1 / xi + g_2 ln(1/xi) + g_3 xi ln(1/xi), Jeffrey & Onishi (1984), beta = a_2 / a_1."""
    g1 = 2 * beta**2 / (1 + beta) ** 3
    g2 = beta * (1 + 7 * beta + beta**2) / (5 * (1 + beta) ** 3)
    g3 = beta * (1 + 18 * beta - 29 * beta**2 + 18 * beta**3 + beta**4) / (42 * (1 + beta) ** 3)
    return g1 / xi + g2 * math.log(1 / xi) + g3 * xi * math.log(1 / xi)


def lambda_pw(eps: float) -> float:
    return 1 / eps - 1 / 5 * math.log(eps) - 1 / 21 * eps * math.log(eps)


def switched(lam: Callable[[float], float], eps: float, eps_dx: float,
             eps_sigma: float = 0.001) -> float:
    """(17') written out: [lam(e) - lam(r(e))] - [lam(e_r) - lam(r(e_r))] below e_r = 3 eps_dx,
    e = max(eps, eps_sigma), r(e) = (e^3 + eps_dx^3)^(1/3); zero from e_r on and in contact."""
    reach = 3.0 * eps_dx
    if eps < 0.0 or eps >= reach:
        return 0.0
    e = max(eps, eps_sigma)

    def resolved(x: float) -> float:
        return (x**3 + eps_dx**3) ** (1.0 / 3.0)

    return lam(e) - lam(resolved(e)) - lam(reach) + lam(resolved(reach))


def lambda_pp_equal(e: float) -> float:
    """(18') for equal spheres."""
    return 1 / (4 * e) - 9 / 40 * math.log(e) - 3 / 112 * e * math.log(e)


@pytest.mark.parametrize("eps", [-0.01, 0.0002, 0.001, 0.003, 0.01, 0.02, 0.024, 0.03, 0.07, 0.1,
                                 0.2, 0.3])
def test_lubrication_factor_formula(eps: float) -> None:
    """(17') with (18'), (19): the regularisation below eps_sigma, the smooth switch-on and no
    correction beyond 3 eps_dx; (18') for equal spheres is 1/(4 eps) - (9/40) ln eps
    - (3/112) eps ln eps."""
    for wall, lam, eps_dx in ((False, lambda_pp_equal, 0.025), (True, lambda_pw, 0.075)):
        got = lubrication_factor(eps, 0.001, eps_dx, wall, 1.0)
        assert got == pytest.approx(switched(lam, eps, eps_dx), rel=1e-12, abs=1e-14)


def test_lubrication_switch_on_is_continuous() -> None:
    """(17') has no jump where it switches on (3 eps_dx), rises monotonically towards contact, and
    near contact is the sharp (17) but for the smoothing: lam(eps_sigma) - lam(eps_dx) to 2 %."""
    for wall, lam, eps_dx in ((False, lambda_pp_equal, 0.025), (True, lambda_pw, 0.075)):
        reach = 3.0 * eps_dx
        assert abs(lubrication_factor(reach * (1 - 1e-9), 0.001, eps_dx, wall, 1.0)) < 1e-6
        values = [lubrication_factor(e, 0.001, eps_dx, wall, 1.0)
                  for e in np.geomspace(0.001, reach, 60)[::-1]]
        assert np.all(np.diff(values) > 0.0)
        sharp = lam(0.001) - lam(eps_dx)
        assert lubrication_factor(0.001, 0.001, eps_dx, wall, 1.0) == pytest.approx(sharp, rel=0.02)


@pytest.mark.parametrize("eps", [0.0005, 0.005, 0.05])
def test_lubrication_force_on_sphere_near_wall(eps: float) -> None:
    params = ContactParams(fluid_dt=DT, viscosity=2e-3)
    r, v = 5e-4, 0.01
    p = sphere_above_wall(np.array([0.0, 0.0, -v]), r, gap=eps * r)
    state = ContactState()
    advance(p, state, wall_box(), params, None, None, 1e-12, 1)
    expected = 6 * math.pi * 2e-3 * r * v * switched(lambda_pw, eps, 0.075)
    assert state.force[0, 2] == pytest.approx(expected, rel=1e-6)
    assert np.allclose(state.force[0, :2], 0.0) and np.allclose(state.torque, 0.0)


def pair_force(r1: float, r2: float, gap: float, params: ContactParams) -> np.ndarray:
    """Lubrication force on both spheres from the pair kernel (one tiny sub-step of
    ``advance``, too short to move them): sphere 1 moving at +0.01 m/s, sphere 2 at -0.02 m/s
    along x, u_n = 0.03."""
    x = [[0.004, 0.005, 0.005], [0.004 + r1 + r2 + gap, 0.005, 0.005]]
    p = Particles.create(x, [r1, r2], 2500.0, velocity=[[0.01, 0, 0], [-0.02, 0, 0]])
    state = ContactState()
    advance(p, state, Geometry.periodic([0.01, 0.01, 0.01]), params, None, None, 1e-18, 1)
    return state.force


@pytest.mark.parametrize("grid", [False, True])
@pytest.mark.parametrize("beta", [1.0, 0.5, 0.25])
def test_pair_lubrication_is_jeffrey_onishi(beta: float, grid: bool) -> None:
    """The pair kernel's force is Jeffrey & Onishi's squeeze force in the relative normal
    velocity, (17') with (18'): F_1 = -6 pi mu a_1 u_n S'(xi), S' the switched S of ``switched``,
    xi = 2 h / (a_1 + a_2), for eps_sigma <= xi < 3 xi_dx (to 1e-6; the former (18) in u_n gave
    twice this for beta = 1), the value at eps_sigma below it, and zero from 3 xi_dx on. With a
    grid the cut-off is the gap cutoff_cells_pp dx; without, the radius fraction eps_pp_dx."""
    a1 = 5e-4
    a2 = beta * a1
    am = 0.5 * (a1 + a2)
    dx = 2 * a1 / 4  # 4 cells per diameter: a cut-off wide enough to span the range
    params = ContactParams(fluid_dt=DT, viscosity=1e-3, grid_spacing=dx if grid else 0.0)
    xi_dx = params.cutoff_gap(False, am) / am if grid else params.eps_pp_dx
    for xi in [0.3 * params.eps_sigma, *np.geomspace(params.eps_sigma, xi_dx, 7)[:-1],
               0.999 * xi_dx, xi_dx, 1.5 * xi_dx, 2.99 * xi_dx, 3.0 * xi_dx, 4.0 * xi_dx]:
        f = pair_force(a1, a2, xi * am, params)
        lam = switched(lambda e: jeffrey_onishi(e, beta), xi, xi_dx, params.eps_sigma)
        expected = -6 * math.pi * 1e-3 * a1 * 0.03 * lam
        assert f[0, 0] == pytest.approx(expected, rel=1e-6, abs=1e-18)
        assert f[1, 0] == -f[0, 0]
        assert np.all(f[:, 1:] == 0.0)
    # the leading term is 6 pi mu (a_1 a_2 / (a_1 + a_2))^2 u_n / h, the same either way round
    h = 1e-3 * am
    lead = 6 * math.pi * 1e-3 * (a1 * a2 / (a1 + a2)) ** 2 * 0.03 / h
    assert -pair_force(a1, a2, h, params)[0, 0] == pytest.approx(lead, rel=0.05)
    assert np.array_equal(pair_force(a2, a1, h, params), pair_force(a1, a2, h, params))


@pytest.mark.parametrize("eps", [0.0005, 0.005, 0.05])
def test_pipe_wall_lubrication_has_the_concave_gap(eps: float) -> None:
    """Inside the pipe the gap is curved in the azimuth: the singular term of (19) carries
    kappa = 2 q^1.5 / (1 + q), q = R_c / (R_c - a) (1.242 for d = 1 mm in a 5 mm pipe)."""
    geometry = Geometry.pipe(0.02, 0.006, 0.005)
    params = ContactParams(fluid_dt=DT, viscosity=1e-3)
    r, v, rc = 5e-4, 0.01, 0.0025
    p = Particles.create([[0.01, 0.003, 0.003 - rc + r + eps * r]], r, 2500.0,
                         velocity=[[0.0, 0.0, -v]])
    state = ContactState()
    advance(p, state, geometry, params, None, None, 1e-12, 1)
    q = rc / (rc - r)
    kappa = 2 * q**1.5 / (1 + q)
    assert kappa == pytest.approx(1.242, abs=1e-3)

    def lam(e: float) -> float:
        return kappa / e - 1 / 5 * math.log(e) - 1 / 21 * e * math.log(e)

    expected = 6 * math.pi * 1e-3 * r * v * switched(lam, eps, 0.075)
    assert state.force[0, 2] == pytest.approx(expected, rel=1e-6)


@pytest.mark.parametrize("power", [0.0, 0.42, 1.0, 1.5, -0.3])
def test_early_range_tests_bound_the_exact_reach(power: float) -> None:
    """The force loop skips a pair beyond R_a + R_b + ``law.reach`` and a wall beyond
    ``wall_reach_bound`` before evaluating the cut-off's power: both bound the exact reach of
    (17') for every radius up to R_max (pairs: mean radius), with a grid and without, for
    cut-off powers inside and outside [0, 1] (where the bound falls back to the exact reach),
    and the wall force is still there just inside the exact reach, zero just outside."""
    r_max = 5e-4
    for dx in (r_max / 8, 0.0):
        params = ContactParams(fluid_dt=DT, viscosity=1e-3, grid_spacing=dx,
                               cutoff_power_pw=power)
        law = law_parameters(params, r_max)
        for r in np.geomspace(0.05, 1.0, 40) * r_max:
            pw = REACH * cutoff(law.eps_pw_dx, law.cdx_pw, law.q_pw, law.dx, r) * r
            pp = REACH * cutoff(law.eps_pp_dx, law.cdx_pp, law.q_pp, law.dx, r) * r
            assert wall_reach_bound(r, law) >= pw
            assert law.reach * (1 + 1e-9) >= pp
        geometry = Geometry.box([0.01, 0.01, 0.01], ["z-"])
        walls = geometry.kernel_walls()
        r = 0.3 * r_max
        reach = REACH * cutoff(law.eps_pw_dx, law.cdx_pw, law.q_pw, law.dx, r) * r
        for gap, touches in ((0.999 * reach, True), (1.001 * reach, False)):
            x = np.array([[0.005, 0.005, r + gap]])
            u = np.array([[0.0, 0.0, -0.01]])
            zero = np.zeros((1, 3))
            f = wall_force(0, 0, x, u, zero, u, zero, np.array([r]), np.array([1.0]), walls,
                           law, 1e-7, 0.0, 0.0, 0.0)
            assert (f[2] != 0.0) == touches
    dry_law = law_parameters(dry(), r_max)
    assert wall_reach_bound(r_max, dry_law) == 0.0 and dry_law.reach == 0.0


def test_lubrication_slows_approach_to_wall() -> None:
    r, v = 5e-4, 0.05
    speeds = {}
    for lub in (False, True):
        params = ContactParams(fluid_dt=DT, lubrication=lub)
        p = sphere_above_wall(np.array([0.0, 0.0, -v]), r, gap=0.07 * r)
        state = ContactState()
        for h in substeps():
            advance(p, state, wall_box(), params, None, None, h, 1)
            if p.position[0, 2] - r < 0.002 * r or p.velocity[0, 2] >= 0.0:
                break
        speeds[lub] = -p.velocity[0, 2]
    assert speeds[False] == pytest.approx(v, rel=1e-12)
    assert speeds[True] < 0.9 * speeds[False]


def test_disabled_contacts_integrate_fluid_increments_only() -> None:
    params = ContactParams(fluid_dt=DT, enabled=False)
    x = np.array([[0.0099, 0.005, 0.005], [0.0099, 0.005, 0.0055]])  # overlapping on purpose
    p = Particles.create(x, 5e-4, 2500.0, velocity=[[0.5, 0, 0], [0, 0, 0]])
    dv = np.array([[0.1, 0.0, 0.0], [0.0, 0.2, 0.0]])
    dw = np.array([[0.0, 0.0, 3.0], [0.0, 0.0, 0.0]])
    dt = 2e-4
    advance(p, ContactState(), Geometry.periodic([0.01, 0.01, 0.01]), params, dv, dw, dt, 50)
    assert p.position[0, 0] == pytest.approx(0.0099 + dt * (0.5 + 0.05) - 0.01, abs=1e-15)
    assert p.position[1, 1] == pytest.approx(0.005 + dt * 0.1, abs=1e-15)
    assert np.allclose(p.velocity, [[0.6, 0, 0], [0, 0.2, 0]])
    assert np.allclose(p.angular_velocity, dw)


def test_fluid_increments_match_closed_form_without_contacts() -> None:
    """Far from walls and each other the sub-stepped (34), (35) reduce to the same closed form."""
    params = ContactParams(fluid_dt=DT)
    p = Particles.create([[0.005, 0.005, 0.005]], 5e-4, 2500.0, velocity=[[0.01, 0, 0]])
    advance(p, ContactState(), wall_box(), params, np.array([[0.0, 0.0, -0.02]]), None, 1e-3, 50)
    assert p.position[0] == pytest.approx([0.005 + 1e-5, 0.005, 0.005 - 1e-5], abs=1e-15)
    assert p.velocity[0] == pytest.approx([0.01, 0.0, -0.02], abs=1e-15)


def test_checkpoint_restart_is_exact() -> None:
    size = [6e-3, 6e-3, 6e-3]
    geometry = Geometry.box(size, ["z-", "z+"])
    pos, species = random_positions(geometry, [1e-3], [60], seed=5)
    rng = np.random.default_rng(6)
    p = Particles.create(pos, 5e-4, 2500.0, velocity=rng.normal(0, 0.1, (60, 3)))
    params = ContactParams(fluid_dt=DT)
    state = ContactState()
    g = np.array([0.0, 0.0, -9.81 * DT])
    for z in ZETA:
        advance(p, state, geometry, params, None, None, z * DT, N_SUB, gravity_dv=z * g)
    p2 = p.copy()
    state2 = ContactState.from_arrays({k: v.copy() for k, v in state.to_arrays().items()})
    for _ in range(5):
        for z in ZETA:
            advance(p, state, geometry, params, None, None, z * DT, N_SUB, gravity_dv=z * g)
            advance(p2, state2, geometry, params, None, None, z * DT, N_SUB, gravity_dv=z * g)
    assert np.array_equal(p.position, p2.position)
    assert np.array_equal(p.angular_velocity, p2.angular_velocity)
    assert np.array_equal(state.force, state2.force)


def test_periodic_wrap_and_pipe_wall() -> None:
    geometry = Geometry.pipe(0.02, 0.006, 0.005)
    params = dry()
    r = 5e-4
    p = Particles.create([[0.0199, 0.003, 0.003 - 0.0025 + r + 1e-6]], r, 2500.0,
                         velocity=[[1.0, 0.0, -0.1]])  # fmt: skip
    collide(p, geometry, params)
    assert 0.0 <= p.position[0, 0] < 0.02
    assert p.velocity[0, 2] == pytest.approx(0.1 * params.restitution_normal, rel=2e-3)


@pytest.mark.parametrize("case", ["wall", "pair"])
def test_resolved_squeeze_plus_lubrication_is_stokes(case: str) -> None:
    """A sphere driven at Re = 1 towards a wall / towards a second sphere, 8 cells per diameter,
    the real engine (``reference.squeeze_approach``): the resolved IBM force plus the contact
    kernel's lubrication force (17') is the exact Stokes force (Brenner's wall / free-surface
    series) within 12 % from h = 0.1 d to 0.035 d, where the start from rest at 0.6 d, the IBM
    ripple of a single step and the small box still show (measured: 1.00-1.09), and within 5 %
    below, down to the last step (0.0016 d; eps_sigma a = 0.0005 d in the benchmark; measured
    1.00-1.03). benchmarks/validate_squeeze.py runs 8, 12, 16 cells from h = 1.4 d: 2-4 %
    (docs/validation_bounce.md). The sharp switch-on (17) with the cut-offs fitted to it fails
    (1.09 of Brenner at 0.03 d), as do the former radius-fraction cut-offs (0.58 of Brenner at
    0.034 d) and the doubled pair formula (1.77 of the pair force at 0.0016 d)."""
    r = squeeze_approach(case, 8, reynolds=1.0, gap0=0.6, gap_end=4e-4)
    d = 2.0 * r.radius
    ratio = (r.force_ibm + r.force_lub) / r.exact(r.gap)
    for hd in (0.1, 0.07, 0.05, 0.035, 0.025, 0.015, 0.01, 0.004, 0.0015, 0.0005):
        k = int(np.argmin(np.abs(np.log(r.gap / (hd * d)))))  # the step nearest that gap
        assert abs(ratio[k] - 1.0) < (0.12 if hd >= 0.035 else 0.05), (r.gap[k] / d, ratio[k])


def test_serial_and_parallel_kernels_agree_bit_for_bit() -> None:
    """Each kernel body compiled twice (``jit.parallel_and_serial``) gives the same numbers."""
    geometry = Geometry.pipe(0.006, 0.006, 0.005)
    pos, _ = random_positions(geometry, [1e-3], [40], seed=3)
    velocity = np.random.default_rng(4).normal(0, 0.2, (40, 3))
    runs = []
    for parallel in (True, False):
        p = Particles.create(pos, 5e-4, 2500.0, velocity=velocity)
        state = ContactState()
        state.prepare(p, geometry, ContactParams(fluid_dt=DT))
        law = law_parameters(ContactParams(fluid_dt=DT), 5e-4)
        build = build_neighbours if parallel else build_neighbours_serial
        forces = compute_forces if parallel else compute_forces_serial
        assert build(p.position, p.radius, geometry.lengths, geometry.periodic, state.ncell,
                     law.reach, 1e-4, state.cell_of, state.cell_start, state.cell_order,
                     state.nb_index, state.nb_count, state.nb_need)  # fmt: skip
        state.nb_disp[:] = 1e-7
        state.wall_disp[:] = 1e-7
        forces(p.position, p.velocity, p.angular_velocity, p.velocity, p.angular_velocity,
               p.radius, state.minv, state.nb_index, state.nb_count, state.nb_disp,
               state.wall_disp, geometry.lengths, geometry.periodic, geometry.kernel_walls(), law,
               1e-6, state.force, state.torque)  # fmt: skip
        runs.append((state.nb_index.copy(), state.nb_count.copy(), state.force.copy(),
                     state.torque.copy(), state.nb_disp.copy(), state.wall_disp.copy()))
    assert np.count_nonzero(runs[0][2]) > 0
    for a, b in zip(*runs, strict=True):
        assert np.array_equal(a, b)


_TWIN_MODULE = '''
import numpy as np
from numba import prange

from pipebed.engine.contacts.jit import parallel_and_serial


def total(x):
    s = 0.0
    for i in prange(x.shape[0]):
        s += x[i]
    return s


total, total_serial = parallel_and_serial(total)
'''

_TWIN_RUN = '''
import json, sys
import numpy as np
import twin_module
x = np.ones(8)
out = {}
for d in (twin_module.total, twin_module.total_serial):
    assert d(x) == 8.0
    out[d.__name__] = [sum(d.stats.cache_hits.values()), sum(d.stats.cache_misses.values()),
                       bool(d.targetoptions.get("parallel", False))]
print(json.dumps(out))
'''


def test_twin_kernels_keep_their_own_cache_entries(tmp_path: Path) -> None:
    """A second process loads both twins from Numba's disk cache, each from its own files: the
    cache keys on the function's name and bytecode, not on the compile options, so one function
    compiled twice would leave one entry, and the parallel kernel would load the serial code."""
    (tmp_path / "twin_module.py").write_text(_TWIN_MODULE)
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache"),
           "PYTHONPATH": os.pathsep.join([str(tmp_path), *sys.path])}  # fmt: skip
    runs = []
    for _ in range(2):
        done = subprocess.run([sys.executable, "-c", _TWIN_RUN], cwd=tmp_path, env=env,
                              capture_output=True, text=True, timeout=300, check=True)  # fmt: skip
        runs.append(json.loads(done.stdout.strip().splitlines()[-1]))
    assert runs[0] == {"total": [0, 1, True], "total_serial": [0, 1, False]}
    assert runs[1] == {"total": [1, 0, True], "total_serial": [1, 0, False]}
    assert len(list((tmp_path / "cache").rglob("*.nbi"))) == 2


def test_list_rebuild_that_overflows_keeps_the_springs() -> None:
    """A neighbour list that outgrows its buffer while the diagnostics rebuild it keeps the
    tangential springs of the contacts in it (the buffers grow, the history is carried over)."""
    geometry = Geometry.periodic([0.01, 0.01, 0.01])
    params = dry()
    r = 5e-4
    a = np.array([0.005, 0.005, 0.005])
    far = [[0.001, 0.001, 0.001], [0.001, 0.004, 0.001], [0.001, 0.001, 0.004],
           [0.001, 0.004, 0.004]]  # fmt: skip
    x = np.array([a, a + [1.99 * r, 0.0, 0.0], *far])
    p = Particles.create(x, r, 2500.0, velocity=[[0, 0, 0], [0, 1e-3, 0], *[[0, 0, 0]] * 4])
    state = ContactState(capacity=2)
    advance(p, state, geometry, params, None, None, 1e-5, 10)
    assert np.any(state.nb_disp != 0.0)
    spring = state.nb_disp[0, 0].copy()
    before = elastic_energy(p, state, geometry, params)
    p.position[2:] = a + 2.1 * r * np.array([[0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]])
    state.valid = False
    after = elastic_energy(p, state, geometry, params)
    assert state.capacity > 2
    slot = list(state.nb_index[0, : state.nb_count[0]]).index(1)
    assert np.array_equal(state.nb_disp[0, slot], spring)
    assert after == pytest.approx(before, rel=1e-12, abs=0.0)
