"""Invariants of the time step that every scene must keep, whatever its models.

- Every operator that writes velocities (the predictor's caller, the pipe-wall forcing, the
  particle forcing, the projection, the flow-rate control) leaves the ghost layers as the
  boundary conditions fill them (docs/conventions.md), so the next reader, the divergence of
  (9) first of all, sees the field it acts on.
- The projection is exact: after every RK stage max |div u| dx / U_b < 1e-12 on every x-plane,
  the periodic seam included, for pipe, box and periodic domains, with and without particles.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pipebed.engine.boundary import PRESSURE, fill_ghosts
from pipebed.engine.pressure import divergence
from pipebed.engine.scene import Scene
from pipebed.engine.simulation import Simulation

U_B = 0.1
SPHERE = {"name": "sphere", "diameter": 1e-3, "density": 2500.0}
FLUID = {"density": 1000.0, "kinematic_viscosity": 1e-6}
NUMERICS = {"cells_per_diameter": 8, "cfl": 0.5}

SCENES = {
    "pipe": {"domain": {"kind": "pipe", "diameter": 5e-3, "length": 1e-3, "box_width": 6e-3}},
    "pipe_spheres": {  # case 1 at 8 cells per diameter, 3 mm long: 17 spheres at 15 %
        "domain": {"kind": "pipe", "diameter": 5e-3, "length": 3e-3, "box_width": 6e-3},
        "species": [SPHERE | {"volume_fraction": 0.15}],
        "gravity": [0.0, 0.0, -9.81],
        "collisions": {"friction": 0.11, "restitution_normal": 0.97,
                       "restitution_tangential": 0.34, "stretch_steps": 8, "lubrication": True},
    },
    "channel": {"domain": {"kind": "box", "size": [2e-3, 2e-3, 2e-3], "walls": ["z-", "z+"]}},
    "duct_spheres": {
        "domain": {"kind": "box", "size": [3e-3, 2e-3, 2e-3],
                   "walls": ["y-", "y+", "z-", "z+"]},
        "species": [SPHERE],
        "particles": [{"species": "sphere", "position": [2.9e-3, 0.62e-3, 0.6e-3],
                       "velocity": [0.05, 0.02, -0.03]},
                      {"species": "sphere", "position": [0.6e-3, 1.4e-3, 1.45e-3],
                       "velocity": [0.0, -0.04, 0.02]}],
    },
    "closed_box_sphere": {  # no flow: a sphere falls across the box, walls on every face
        "domain": {"kind": "box", "size": [2e-3, 2e-3, 2e-3],
                   "walls": ["x-", "x+", "y-", "y+", "z-", "z+"]},
        "species": [SPHERE],
        "particles": [{"species": "sphere", "position": [0.62e-3, 1.0e-3, 1.3e-3],
                       "velocity": [0.0, 0.01, -0.05]}],
        "gravity": [0.0, 0.0, -9.81],
    },
    "periodic_array": {  # the Stokes array, the sphere across the x seam
        "domain": {"kind": "periodic", "size": [2.5e-3, 2e-3, 2e-3]},
        "species": [SPHERE],
        "particles": [{"species": "sphere", "position": [0.1e-3, 1e-3, 1e-3], "fixed": True}],
    },
}


def make_scene(name: str) -> Scene:
    data = {"name": name, "gravity": [0.0, 0.0, 0.0], "fluid": FLUID, "numerics": NUMERICS,
            "run": {"steps": 4}} | SCENES[name]
    if name != "closed_box_sphere":
        data["flow"] = {"bulk_velocity": U_B}
    return Scene.model_validate(data)


def ghost_defect(f: np.ndarray, component: int, walled: np.ndarray) -> float:
    """Largest difference between the ghosts of f and those the boundary conditions give."""
    filled = f.copy()
    fill_ghosts(filled, component, walled)
    return float(np.abs(filled - f).max())


def plane_divergence(sim: Simulation) -> np.ndarray:
    """max over each x-plane of |div u| dx / U_b."""
    div = np.empty(sim.grid.shape)
    divergence(sim.u, sim.v, sim.w, sim.grid.dx, 1.0, div)
    return np.abs(div).max(axis=(1, 2)) * sim.grid.dx / U_B


def writers(sim: Simulation) -> dict[str, tuple[object, str]]:
    out = {"projection": (sim.pressure, "project")}
    if sim.wall is not None:
        out["pipe-wall forcing"] = (sim.wall, "force")
    if sim.particle_model is not None:
        out["particle forcing"] = (sim.particle_model, "stage")
    if sim.flow is not None:
        out["flow-rate control"] = (sim.flow, "correct")
    return out


@pytest.mark.parametrize("name", list(SCENES))
def test_every_writer_leaves_the_ghosts_filled_and_every_stage_is_divergence_free(name):
    sim = Simulation(make_scene(name))
    if "spheres" in name or "sphere" in name or "array" in name:
        assert sim.particles is not None and len(sim.particles) >= 1
    if name == "pipe_spheres":
        assert len(sim.particles) >= 12 and sim.grid.dx == pytest.approx(1.25e-4)
    walled = sim.walled
    defects: list[str] = []

    def checked(label: str, method):
        def call(*args, **kwargs):
            method(*args, **kwargs)
            fields = [sim.u, sim.v, sim.w]
            for c, f in enumerate(fields):
                bad = ghost_defect(f, c, walled)
                if bad > 0.0:
                    defects.append(f"{label}: ghosts of component {c} off by {bad:.2e}")
        return call

    for label, (owner, attr) in writers(sim).items():
        setattr(owner, attr, checked(label, getattr(owner, attr)))
    stage = sim.stage
    worst: list[float] = []

    def measured_stage(k: int, dt: float) -> None:
        stage(k, dt)
        assert ghost_defect(sim.p, PRESSURE, walled) == 0.0, f"pressure ghosts, stage {k}"
        planes = plane_divergence(sim)
        worst.append(float(planes.max()))
        assert (planes < 1e-12).all(), (
            f"{name}, step {sim.step_count + 1}, stage {k}: max |div u| dx / U_b = "
            f"{planes.max():.2e} on x-plane {int(planes.argmax())} of {planes.size}")

    sim.stage = measured_stage
    sim.run_steps(4)
    assert len(worst) == 12
    assert not defects, "\n".join(defects[:6])


def stokes_array(t_end_steps: float) -> Simulation:
    """A small Zick & Homsy array (stokes_array.toml at 8 cells per diameter in a 2 mm cube):
    one fixed sphere in a periodic box, Re = 1, run to t_end = t_end_steps nominal steps."""
    data = {"name": "stokes_small", "gravity": [0.0, 0.0, 0.0],
            "fluid": {"density": 1000.0, "kinematic_viscosity": 1e-3},
            "domain": {"kind": "periodic", "size": [2e-3, 2e-3, 2e-3]},
            "flow": {"bulk_velocity": 1e-3},
            "species": [SPHERE],
            "particles": [{"species": "sphere", "position": [1e-3, 1e-3, 1e-3], "fixed": True}],
            "numerics": {"cells_per_diameter": 8, "cfl": 0.5},
            "run": {"t_end": 1.0}}
    dt = Scene.model_validate(data).derived().dt
    data["run"] = {"t_end": t_end_steps * dt}
    return Simulation(Scene.model_validate(data))


def reported(sim: Simulation) -> np.ndarray:
    return np.array([sim.particle_model.hydrodynamic_force[0, 0], sim.pressure_gradient()])


def test_a_run_ending_between_steps_reports_the_steady_force_in_its_last_frame():
    """t_end = 360.37 nominal steps: the last step is cut to 0.37 dt to land on t_end; its frame
    reported the force 35 % and the pressure gradient 55 % off the steady values of the frames
    before it."""
    sim = stokes_array(360.37)
    values = []
    while sim.proceed():
        sim.step()
        values.append(reported(sim))
    assert sim.t == pytest.approx(sim.derived.time_limit, rel=1e-12)
    assert len(values) == 361 and sim.dt == pytest.approx(0.37 * sim.derived.dt, rel=1e-6)
    steady = values[-10]
    assert np.abs(values[-2] / steady - 1.0).max() < 1e-4, "not steady: the test is moot"
    change = np.abs(values[-1] / steady - 1.0)
    assert change.max() < 1e-3, f"last frame off by {change} (force, pressure gradient)"


def test_one_short_step_after_a_steady_state_reports_the_steady_force():
    """One step of dt / 100 after the steady state: Uhlmann's target (slip relaxed in full
    every stage) reported the force 19x and the pressure gradient 31x too large."""
    sim = stokes_array(1e4)
    sim.run_steps(360)
    steady = reported(sim)
    sim.derived = dataclasses.replace(sim.derived, time_limit=sim.t + sim.dt / 100.0)
    sim.step()
    assert sim.dt == pytest.approx(sim.derived.dt / 100.0, rel=1e-6)
    change = np.abs(reported(sim) / steady - 1.0)
    assert change.max() < 1e-3, f"changed by {change} (force, pressure gradient)"
