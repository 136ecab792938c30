"""Particles coupled to the flow through ``Simulation`` (method.md sections 2, 3, 5).

References: Zick & Homsy (1982) for the drag of a simple cubic array
(docs/validation.md); the others are exact properties (Galilean invariance, symmetry,
a neutrally buoyant sphere at rest).
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.signal import savgol_filter

from pipebed.engine.extremes import sphere_in_box
from pipebed.engine.scene import Scene, apply_overrides
from pipebed.engine.simulation import Simulation

SCENES = Path(__file__).resolve().parents[1] / "scenes"
K_ZICK_HOMSY = 2.810  # phi = 0.064


def simulation(data: dict[str, Any], overrides: list[str] | None = None) -> Simulation:
    return Simulation(Scene.model_validate(apply_overrides(data, overrides or [])))


def drag_coefficient(cells: int) -> float:
    """K = F / (6 pi mu a U) of the Zick & Homsy array, run until steady."""
    data = tomllib.loads((SCENES / "stokes_array.toml").read_text())
    sim = simulation(data, [f"numerics.cells_per_diameter={cells}", "run.steps=100000",
                            "run.t_end=1.0"])
    scene = sim.scene
    mu = scene.fluid.density * scene.fluid.kinematic_viscosity
    a, u_s = 0.5e-3, 1.0e-3
    k_old = math.inf
    for _ in range(200):
        sim.run_steps(25)
        k = sim.particle_model.hydrodynamic_force[0, 0] / (6.0 * math.pi * mu * a * u_s)
        if abs(k - k_old) < 1e-5 * k:
            break
        k_old = k
    else:
        pytest.fail("the drag did not become steady")
    np.testing.assert_allclose(sim.particles.position[0], 1.0075e-3)
    return k


def test_stokes_array_drag_converges() -> None:
    """Zick & Homsy, phi = 0.064: the error shrinks from 8 to 12 cells per diameter (16 in the
    slow test); measured K = 2.922 (+4.0 %) and 2.846 (+1.3 %)."""
    err = [abs(drag_coefficient(c) / K_ZICK_HOMSY - 1.0) for c in (8, 12)]
    assert err[0] < 0.06
    assert err[1] < 0.7 * err[0]


@pytest.mark.slow
def test_stokes_array_drag_at_16_cells() -> None:
    """Measured K = 2.822 (+0.41 %)."""
    assert drag_coefficient(16) == pytest.approx(K_ZICK_HOMSY, rel=0.05)


def _history(sim: Simulation, n: int) -> np.ndarray:
    out = []
    for _ in range(n):
        sim.step()
        p = sim.particles
        out.append(np.concatenate((p.velocity[0], p.angular_velocity[0])))
    return np.array(out)


@pytest.mark.parametrize("ratio", [0.5, 1.0, 1.05, 2.5, 10.0, 100.0])
def test_settling_sphere_is_stable(ratio: float) -> None:
    """A sphere released from rest in a closed box: finite, no growing oscillation around a
    smoothed signal, moving the way its net weight points, no spurious spin; at ratio 1 it stays
    at rest exactly."""
    sim = simulation(sphere_in_box(ratio))
    h = _history(sim, 100)
    assert np.isfinite(h).all()
    w = h[:, 2]
    if ratio == 1.0:
        np.testing.assert_array_equal(h, 0.0)
        np.testing.assert_allclose(sim.particles.position[0], [1.5e-3, 1.5e-3, 2e-3], rtol=0)
        return
    scale = np.abs(w).max()
    assert np.sign(w[-1]) == np.sign(1.0 - ratio)
    # after a start-up transient of a few steps (strongest at low ratios) it accelerates
    # monotonically
    assert np.all(np.abs(w[11:]) >= np.abs(w[10:-1]))
    residual = np.abs(w - savgol_filter(w, 21, 3))[10:-10]
    half = residual.size // 2
    assert residual.max() < 2e-2 * scale
    assert residual[half:].max() <= residual[:half].max() + 1e-5 * scale  # decays, never grows
    radius = 0.5e-3
    assert np.abs(h[:, 3:]).max() * radius < 5e-3 * scale
    assert np.abs(h[:, :2]).max() < 5e-3 * scale


def test_neutrally_buoyant_sphere_moves_with_uniform_flow() -> None:
    """Galilean invariance: a sphere of density ratio 1 carried by a uniform flow through a
    periodic box keeps the flow's velocity and disturbs nothing."""
    u_b = 0.01
    sim = simulation(sphere_in_box(1.0, kind="periodic", flow=u_b, velocity=(u_b, 0.0, 0.0)))
    x0 = sim.particles.position[0, 0]
    h = _history(sim, 60)
    np.testing.assert_allclose(h[:, 0], u_b, rtol=2e-3)
    assert np.abs(h[:, 1:3]).max() < 2e-3 * u_b
    assert np.abs(h[:, 3:]).max() * 0.5e-3 < 2e-3 * u_b
    travelled = sim.particles.position[0, 0] - x0
    assert travelled == pytest.approx(u_b * sim.t, rel=2e-3)
    assert np.abs(sim.u[1:-1, 1:-1, 1:-1] - u_b).max() < 1e-2 * u_b


def test_spinning_sphere_keeps_no_spurious_rotation() -> None:
    """A sphere spun about z in quiescent fluid: the spin decays monotonically, and neither a
    rotation about x, y nor a translation appears."""
    omega = 10.0
    sim = simulation(sphere_in_box(2.5, gravity=(0.0, 0.0, 0.0), spin=(0.0, 0.0, omega)))
    # the scene's velocity scale ignores the spin of hand-placed particles; give the guard one
    sim.derived = dataclasses.replace(sim.derived, velocity_scale=omega * 0.5e-3)
    h = _history(sim, 60)
    wz = h[:, 5]
    assert np.all(np.diff(wz) < 0.0)
    assert 0.0 < wz[-1] < omega
    assert np.abs(h[:, 3:5]).max() < 1e-3 * omega
    assert np.abs(h[:, :3]).max() < 1e-3 * omega * 0.5e-3
