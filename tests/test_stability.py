"""Numerical stability at the extremes (issue 8): every scene below either runs soundly
(finite, bounded, no growing overlap, flow rate held, particles inside the pipe) or is refused
up front with a message that says why. Small grids here; the same checks at larger sizes run in
benchmarks/tradeoff.py. Density ratios 0.5 ... 100 are in tests/test_particles_flow.py."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydantic import ValidationError

from engine.contacts import max_overlaps
from engine.scene import Scene, format_errors
from engine.simulation import Simulation

CASE1_COARSE = ["numerics.cells_per_diameter=6", "run.steps=40"]



def run_soundly(scene: Scene, steps: int) -> Simulation:
    sim = Simulation(scene)
    c = sim.contacts
    target = scene.flow.bulk_velocity * math.pi * scene.domain.diameter**2 / 4.0
    overlaps = []
    for _ in range(steps):
        sim.step()
        assert abs(sim.flow_rate() / target - 1.0) < 1e-10
        if c:
            overlaps.append(max(max_overlaps(sim.particles, c.state, c.geometry, c.params)))
    pt = sim.particles
    assert np.isfinite(pt.position).all() and np.isfinite(pt.velocity).all()
    assert np.abs(pt.velocity).max() < 20.0 * scene.flow.bulk_velocity
    centre = sim.wall.centre
    r = np.hypot(pt.position[:, 1] - centre[0], pt.position[:, 2] - centre[1]) + pt.radius
    assert r.max() < sim.wall.radius * 1.02, "a particle left the pipe"
    if c:
        # the soft-sphere overlap scales with the impact speed times N dt: it stays bounded
        assert max(overlaps) < 0.1, f"overlap reached {max(overlaps):.3f} of a diameter"
    return sim


@pytest.mark.parametrize("cells", [4, 6])
def test_coarse_grids(scenes_dir, cells):
    """4 and 6 cells per diameter: case 1 runs; case 3 (small spheres of 2 and 3 cells) is
    refused, naming the species and the resolution it needs."""
    scene = Scene.from_file(scenes_dir / "case1.toml",
                            [f"numerics.cells_per_diameter={cells}", "run.steps=30"])
    run_soundly(scene, 30)
    with pytest.raises(ValidationError) as info:
        Scene.from_file(scenes_dir / "case3.toml", [f"numerics.cells_per_diameter={cells}"])
    msg = " ".join(format_errors(info.value))
    assert "species.1.diameter" in msg and "cells_per_diameter >= 8" in msg


@pytest.mark.parametrize("density,nu,theta", [(1420.0, 7e-6, 0.5), (7000.0, 1e-6, 0.005)])
def test_shields_number_range(scenes_dir, density, nu, theta):
    """theta = 0.5 (rho_p / rho_f = 1.42, Re_b = 131) and 0.005 (7.0, Re_b = 920)."""
    scene = Scene.from_file(scenes_dir / "case1.toml", CASE1_COARSE + [
        f"species.0.density={density}", f"fluid.kinematic_viscosity={nu}"])
    assert scene.derived().shields["large"] == pytest.approx(theta, rel=0.02)
    run_soundly(scene, 40)


def test_light_spheres_in_a_coarse_pipe_flow_are_refused(scenes_dir):
    with pytest.raises(ValidationError) as info:
        Scene.from_file(scenes_dir / "case1.toml", CASE1_COARSE + ["species.0.density=1060"])
    msg = " ".join(format_errors(info.value))
    assert "species.0.density" in msg and "unstable" in msg and "cells per diameter" in msg


def test_reynolds_2000(scenes_dir):
    scene = Scene.from_file(scenes_dir / "case2.toml",
                            CASE1_COARSE + ["flow.bulk_velocity=0.4", "numerics.dt=6e-5"])
    assert scene.derived().reynolds_bulk == pytest.approx(2000.0, rel=1e-3)
    run_soundly(scene, 40)


def test_dense_settled_bed(scenes_dir):
    """A bed settled by the contact model (locally near random close packing), then sheared."""
    scene = Scene.from_file(scenes_dir / "case1.toml",
                            CASE1_COARSE + ["run.initial=\"settled\"",
                                            "species.0.volume_fraction=0.25"])
    sim = run_soundly(scene, 20)
    assert "settled_start" in sim.models


def test_particles_touching_at_start(scenes_dir):
    """Spheres placed in contact with each other and with the pipe wall."""
    d, r_pipe, c = 1e-3, 2.5e-3, 3e-3
    z_wall = c - r_pipe + d / 2.0
    particles = [
        {"species": "large", "position": [5e-3, c, z_wall]},
        {"species": "large", "position": [5e-3 + d, c, z_wall]},
        {"species": "large", "position": [5e-3 + d / 2.0, c, z_wall + d * math.sqrt(3) / 2]},
    ]
    scene = Scene.model_validate({
        **Scene.from_file(scenes_dir / "case1.toml", CASE1_COARSE).model_dump(exclude_none=True),
        "species": [{"name": "large", "diameter": d, "density": 2500.0}],
        "particles": particles,
    })
    run_soundly(scene, 40)


def test_time_step_limit_refused_or_adapted(scenes_dir):
    with pytest.raises(ValidationError) as info:
        Scene.from_file(scenes_dir / "case2.toml", CASE1_COARSE + ["numerics.dt=1e-3"])
    msg = " ".join(format_errors(info.value))
    assert "numerics.dt" in msg and "stability limit" in msg and "give numerics.cfl" in msg
    data = Scene.from_file(scenes_dir / "case2.toml", CASE1_COARSE).model_dump(exclude_none=True)
    data["numerics"] = {"cells_per_diameter": 6, "cfl": 1.6}
    scene = Scene.model_validate(data)
    sim = run_soundly(scene, 20)
    assert sim.dt <= 1.6 * sim.grid.dx / (2 * 0.3678) * 1.0001
