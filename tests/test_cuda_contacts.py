"""The collision and lubrication sub-steps on the device (engine/cuda/contacts.py) against the
host ``engine.contacts.integration.advance``, stage by stage, to 1e-12 relative to the scale of
each quantity: a head-on collision (spring-dashpot), a sphere sliding on the pipe wall with
friction (tangential history), a lubricated approach (pair and wall), a Verlet-list rebuild in
the middle of a stage with lists that overflow and grow, a dozen spheres in a short periodic pipe
(two fixed), and the contact-free update; each on both device paths (one launch of one block
per stage, and five launches per sub-step).

Without a GPU (CI) everything runs under Numba's CUDA simulator, which tests/conftest.py switches
on unless PIPEBED_TEST_GPU=1 asks for the real device.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from pipebed.engine.contacts import integration as host
from pipebed.engine.contacts.state import ContactState
from pipebed.engine.cuda import contacts as dev
from pipebed.engine.rigid import ContactParams, Geometry, Particles

TOL = 1e-12
R = 1.0e-3
RHO = 2500.0
DT = 1.0e-4
"""Fluid step: a dry collision lasts 8 DT (``ContactParams.stretch_steps``)."""


@pytest.fixture(autouse=True, params=["one block", "launches"])
def path(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """Each test on both device paths: a stage as one launch of one block (``_stage_kernel``),
    and as five launches per sub-step."""
    monkeypatch.setattr(dev, "ONE_BLOCK_MAX", 10**9 if request.param == "one block" else 0)
    return request.param


Increments = Callable[[Particles, int], tuple[np.ndarray, np.ndarray]]


def _rest(p: Particles, stage: int) -> tuple[np.ndarray, np.ndarray]:
    n = len(p)
    return np.zeros((n, 3)), np.zeros((n, 3))


def _same(name: str, got: np.ndarray, want: np.ndarray) -> None:
    scale = max(float(np.max(np.abs(want), initial=0.0)), 1e-300)
    err = float(np.max(np.abs(got - want), initial=0.0)) / scale
    assert err <= TOL, f"{name}: device - host = {err:.3g} of its scale {scale:.3g}"


def _compare(p_dev: Particles, s_dev: ContactState, p_host: Particles, s_host: ContactState
             ) -> None:  # fmt: skip
    _same("position", p_dev.position, p_host.position)
    _same("velocity", p_dev.velocity, p_host.velocity)
    _same("angular velocity", p_dev.angular_velocity, p_host.angular_velocity)
    assert s_dev.n == s_host.n
    if s_host.n == 0:  # contacts off: the state was never sized
        return
    _same("force", s_dev.force, s_host.force)
    _same("torque", s_dev.torque, s_host.torque)
    _same("wall springs", s_dev.wall_disp, s_host.wall_disp)
    assert s_dev.capacity == s_host.capacity
    assert s_dev.valid == s_host.valid
    np.testing.assert_array_equal(s_dev.nb_count, s_host.nb_count)
    for i in range(len(p_host)):
        c = s_host.nb_count[i]
        np.testing.assert_array_equal(s_dev.nb_index[i, :c], s_host.nb_index[i, :c])
        _same(f"pair springs of {i}", s_dev.nb_disp[i, :c], s_host.nb_disp[i, :c])
    _same("list positions", s_dev.ref_position, s_host.ref_position)


def _run(p: Particles, geometry: Geometry, params: ContactParams, stages: int, n_sub: int,
         increments: Increments = _rest, capacity: int = 16,
         ) -> list[tuple[Particles, ContactState]]:  # fmt: skip
    """The host and the device advance over ``stages`` stages of DT from copies of ``p``,
    compared after every stage; returns the host's particles and state after each stage."""
    p_host, p_dev = p.copy(), p.copy()
    s_host, s_dev = ContactState(capacity=capacity), ContactState(capacity=capacity)
    history = []
    for k in range(stages):
        dv, dw = increments(p_host, k)
        host.advance(p_host, s_host, geometry, params, dv, dw, DT, n_sub)
        dev.advance(p_dev, s_dev, geometry, params, dv, dw, DT, n_sub)
        _compare(p_dev, s_dev, p_host, s_host)
        history.append((p_host.copy(), ContactState.from_arrays(s_host.to_arrays())))
    return history


def _params(**kw: float | bool) -> ContactParams:
    return ContactParams(fluid_dt=DT, **kw)


def test_head_on_collision_matches_the_host() -> None:
    """Two spheres 4 um apart meet at 0.2 m/s: the spring-dashpot (20)-(22) acts for most of the
    run (dry, lubrication off), and they slow down."""
    geometry = Geometry.box([0.01, 0.01, 0.01], ["y-", "y+"])
    gap = 4.0e-6
    p = Particles.create([[0.005 - R - gap / 2, 0.005, 0.005], [0.005 + R + gap / 2, 0.005, 0.005]],
                         R, RHO, velocity=[[0.1, 0.0, 0.0], [-0.1, 0.0, 0.0]])  # fmt: skip
    hist = _run(p, geometry, _params(lubrication=False), stages=4, n_sub=10)
    last, state = hist[-1]
    assert state.force[0, 0] < 0.0 < state.force[1, 0]  # repelled
    assert 0.0 < last.velocity[0, 0] < 0.099
    np.testing.assert_allclose(state.force[0], -state.force[1], rtol=0, atol=1e-15)


def test_sliding_on_the_pipe_wall_with_friction_matches_the_host() -> None:
    """A sphere pressed into the pipe wall by its weight, sliding along the axis and spinning
    slowly: the tangential spring (23)-(25) is loaded, capped by Coulomb friction (|F_t| =
    mu_c |F_n| at the end of some stages, not all) and turns the sphere (27)."""
    geometry = Geometry.pipe(0.01, 0.01, 0.008)
    centre_r = 0.004 - R + 1.0e-6  # 1 um overlap with the wall, below the axis
    p = Particles.create([[0.005, 0.005, 0.005 - centre_r]], R, RHO,
                         velocity=[[3.0e-3, 0.0, 0.0]], angular_velocity=[[0.0, 0.5, 0.0]])

    def pressed(p: Particles, stage: int) -> tuple[np.ndarray, np.ndarray]:
        dv = np.zeros((1, 3))
        dv[0, 2] = -9.81 * DT  # the weight, towards the wall
        return dv, np.zeros((1, 3))

    hist = _run(p, geometry, _params(lubrication=False), stages=4, n_sub=10, increments=pressed)
    ratio = []
    for _, state in hist:
        f = state.force[0]
        assert f[2] > 0.0 and state.wall_disp[0, 0, 0] > 0.0 and state.torque[0, 1] > 0.0
        ratio.append(np.hypot(f[0], f[1]) / (0.11 * f[2]))
    assert max(ratio) == pytest.approx(1.0, abs=1e-12) and min(ratio) < 0.999


def test_lubricated_approach_matches_the_host() -> None:
    """Two spheres closing at 2 cm/s with gaps of a few per cent of R, and a third one moving
    onto a plane wall: the lubrication (17'), (18') of the pair and (19) of the wall."""
    geometry = Geometry.box([0.01, 0.01, 0.01], ["z-", "z+"])
    p = Particles.create([[0.004 - R - 2.0e-5, 0.005, 0.005], [0.004 + R + 2.0e-5, 0.005, 0.005],
                          [0.008, 0.005, R + 3.0e-5]], R, RHO,
                         velocity=[[0.01, 0.0, 0.0], [-0.01, 0.0, 0.0],
                                   [0.0, 0.0, -0.02]])  # fmt: skip
    hist = _run(p, geometry, _params(), stages=3, n_sub=5)
    for last, state in hist:
        assert state.force[0, 0] < 0.0 < state.force[1, 0]  # squeeze resists the approach
        assert state.force[2, 2] > 0.0  # the wall pushes back
        gap = np.linalg.norm(last.position[1] - last.position[0]) - 2 * R
        assert gap > 0.0 and last.position[2, 2] - R > 0.0  # never in contact


def test_rebuild_in_the_middle_of_a_stage_with_growing_lists_matches_the_host() -> None:
    """Fast spheres in a periodic box with one-slot lists: the first build overflows and grows,
    and a sphere crossing more than skin / 2 (0.1 mm) within the stage forces a rebuild at a
    sub-step after the first (its reference position is neither the start nor the end), while two
    spheres in contact keep their tangential spring across the rebuild."""
    geometry = Geometry.periodic_box([0.012, 0.012, 0.012])
    dx = np.sqrt((2.0 * R - 1.0e-6) ** 2 - 2.0e-4**2)  # 1 um overlap, off-centre
    p = Particles.create([[0.003, 0.006, 0.006], [0.003 + dx, 0.006, 0.0062],
                          [0.007, 0.006, 0.006], [0.0105, 0.009, 0.003]], R, RHO,
                         velocity=[[0.0, 0.0, 1.0e-4], [0.0, 0.0, -1.0e-4], [0.0, 0.0, 0.0],
                                   [3.0, 0.0, 0.0]])  # fmt: skip
    start = p.position.copy()
    hist = _run(p, geometry, _params(lubrication=False), stages=2, n_sub=8, capacity=1)
    last, state = hist[0]
    assert state.capacity > 1
    assert not np.allclose(state.ref_position[3], start[3])
    assert not np.allclose(state.ref_position[3], last.position[3])
    assert np.all(state.nb_disp[0, :state.nb_count[0]].any(axis=1) == (
        state.nb_index[0, :state.nb_count[0]] == 1))  # the spring of the pair 0-1 only


def test_spheres_in_a_periodic_pipe_match_the_host() -> None:
    """Fourteen spheres of two sizes in a short periodic pipe, two of them fixed: two rows of six
    along the axis some 20 um apart (the gaps close across the periodic ends too), two near the
    wall, random velocities and spins, the fluid increments of a mean flow and lubrication: a
    few stages of collisions among themselves, with the fixed ones and the wall."""
    rng = np.random.default_rng(16)
    spacing = 2.0 * R + 2.0e-5
    geometry = Geometry.pipe(6 * spacing, 0.012, 0.01)
    rows = [[spacing * (k + 0.5) + rng.uniform(-1.0e-5, 1.0e-5), 0.006 + dy, 0.006]
            for dy in (-1.1e-3, 1.1e-3) for k in range(6)]
    wall = [[0.003, 0.006, 0.006 - 0.004 + 1.5e-5], [0.009, 0.006 + 0.004 - 1.5e-5, 0.006]]
    radius = np.where(np.arange(14) % 5 == 4, 0.9 * R, R)
    fixed = np.isin(np.arange(14), [0, 9])
    free = ~fixed[:, None]
    velocity = rng.normal(0.0, 0.3, (14, 3)) * free
    velocity[12:] = [[0.1, 0.0, -0.3], [0.0, 0.3, 0.1]]  # onto the wall
    p = Particles.create(np.array(rows + wall), radius, RHO, fixed=fixed, velocity=velocity,
                         angular_velocity=rng.normal(0.0, 50.0, (14, 3)) * free)

    def flow(p: Particles, stage: int) -> tuple[np.ndarray, np.ndarray]:
        dv = np.zeros((len(p), 3))
        dv[:, 0] = 0.01 * DT / (1.0 + stage)
        return dv, 0.1 * rng.normal(0.0, 1.0, (len(p), 3))

    hist = _run(p, geometry, _params(), stages=3, n_sub=6, increments=flow)
    for last, _ in hist:
        np.testing.assert_array_equal(last.position[fixed], p.position[fixed])
    assert any(np.any(s.nb_disp != 0.0) for _, s in hist)
    assert any(np.any(s.wall_disp != 0.0) for _, s in hist)


def test_free_motion_matches_the_host() -> None:
    """Contacts off: the closed form of (34), (35), positions wrapped along the periodic axis."""
    geometry = Geometry.pipe(0.012, 0.012, 0.01)
    p = Particles.create([[0.0119, 0.006, 0.006], [0.001, 0.005, 0.007], [0.006, 0.006, 0.004]],
                         R, RHO, velocity=[[2.0, 0.0, 0.1], [-15.0, 0.1, 0.0], [1.0, 1.0, 1.0]],
                         fixed=[False, False, True])  # fmt: skip

    def kick(p: Particles, stage: int) -> tuple[np.ndarray, np.ndarray]:
        return np.full((len(p), 3), 0.01), np.full((len(p), 3), 0.5)

    _run(p, geometry, _params(enabled=False), stages=2, n_sub=4, increments=kick)
