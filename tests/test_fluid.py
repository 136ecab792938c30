"""The fluid solver against analytic solutions (shared/reference/validation.md, Fluid)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from engine.pressure import divergence
from engine.scene import Scene
from engine.simulation import Simulation


def fitted_order(h: list[float], err: list[float]) -> float:
    """Least-squares slope of log(err) against log(h)."""
    return float(np.polyfit(np.log(h), np.log(err), 1)[0])


def taylor_green(n: int, nu: float, t_end: float, dt: float, amplitude: float = 1e-6
                 ) -> tuple[Simulation, float, list[float]]:
    """Low-Reynolds Taylor-Green vortex in a 2 pi periodic box; returns the max relative
    error of u against U sin x cos y cos z exp(-3 nu t) and the divergence after each step."""
    L = 2.0 * math.pi
    scene = Scene.model_validate({
        "fluid": {"density": 1.0, "kinematic_viscosity": nu},
        "domain": {"kind": "periodic", "size": [L, L, L]},
        "gravity": [0.0, 0.0, 0.0],
        "numerics": {"dx": L / n, "dt": dt},
        "run": {"t_end": t_end},
    })
    sim = Simulation(scene)
    g = sim.grid
    X = [g.coordinates(0, a) for a in range(3)]
    Y = [g.coordinates(1, a) for a in range(3)]
    x, y, z = np.meshgrid(*X, indexing="ij")
    sim.u[:] = amplitude * np.sin(x) * np.cos(y) * np.cos(z)
    x, y, z = np.meshgrid(*Y, indexing="ij")
    sim.v[:] = -amplitude * np.cos(x) * np.sin(y) * np.cos(z)
    divs = []
    div = np.zeros(g.shape)
    while sim.proceed():
        sim.step()
        divergence(sim.u, sim.v, sim.w, g.dx, 1.0, div)
        divs.append(float(np.abs(div).max() * g.dx / amplitude))
    x, y, z = np.meshgrid(*X, indexing="ij")
    exact = amplitude * np.sin(x) * np.cos(y) * np.cos(z) * math.exp(-3.0 * nu * sim.t)
    inner = (slice(1, -1),) * 3
    err = float(np.abs(sim.u[inner] - exact[inner]).max() / amplitude)
    return sim, err, divs


def test_taylor_green_spatial_order_and_divergence():
    nu, t_end = 1.0, 0.1
    hs, errs = [], []
    for n in (8, 16, 32):
        dx = 2.0 * math.pi / 32
        dt = 0.05 * dx * dx / nu   # fixed, small: the time error stays far below the spatial
        sim, err, divs = taylor_green(n, nu, t_end, dt)
        assert max(divs) < 1e-12, f"divergence after projection {max(divs):.2e} at n={n}"
        hs.append(sim.grid.dx)
        errs.append(err)
    order = fitted_order(hs, errs)
    assert abs(order - 2.0) <= 0.2, f"spatial order {order:.2f}, errors {errs}"


def test_taylor_green_time_order():
    """RK3 with the SMAC split: the time error falls at least 4x per halving of dt."""
    nu, n, t_end = 1.0, 16, 0.2
    dx = 2.0 * math.pi / n
    ref = taylor_green(n, nu, t_end, 0.005 * dx * dx)[0].u.copy()
    errs, dts = [], []
    for f in (0.12, 0.06, 0.03):
        dt = f * dx * dx
        sim = taylor_green(n, nu, t_end, dt)[0]
        errs.append(float(np.abs(sim.u - ref).max()))
        dts.append(dt)
    order = fitted_order(dts, errs)
    print(f"time order {order:.2f}")
    assert order >= 2.0, f"time order {order:.2f}, errors {errs}"


def settle_plug(scene: Scene, relative_change: float = 1e-7) -> Simulation:
    """Start from a uniform plug at the bulk velocity and run to the steady state."""
    sim = Simulation(scene)
    sim.u[:] = scene.flow.bulk_velocity
    sim.step()
    prev = sim.u.copy()
    while sim.proceed():
        sim.run_steps(100)
        change = np.abs(sim.u - prev).max() / scene.flow.bulk_velocity
        prev[:] = sim.u
        if change < relative_change:
            return sim
    pytest.fail(f"no steady state by t = {sim.t}: change per 100 steps {change:.2e}")


def pipe_error(sim: Simulation) -> float:
    g, wall = sim.grid, sim.wall
    pts = wall.points[0]
    y = g.coordinates(0, 1)[pts.fluid_j] - wall.centre[0]
    z = g.coordinates(0, 2)[pts.fluid_k] - wall.centre[1]
    u_b = sim.scene.flow.bulk_velocity
    exact = 2.0 * u_b * (1.0 - (y**2 + z**2) / wall.radius**2)
    numeric = sim.u[1:-1][:, pts.fluid_j, pts.fluid_k].mean(axis=0)
    return float(np.sqrt(np.mean((numeric - exact) ** 2)) / u_b)


def test_poiseuille_pipe_order_pressure_gradient_and_flow_rate(scenes_dir):
    errs, hs = [], []
    results = {}
    for cells in (20, 30, 40):
        scene = Scene.from_file(scenes_dir / "poiseuille.toml", [
            f"numerics.dx={5e-3 / cells}", f"domain.length={2 * 5e-3 / cells}",
            "run.t_end=2.0"])
        sim = settle_plug(scene)
        errs.append(pipe_error(sim))
        hs.append(sim.grid.dx)
        mu, u_b, d = 1e-2, 0.2, 5e-3
        results[cells] = (sim.pressure_gradient() / (-32.0 * mu * u_b / d**2),
                          sim.flow_rate() / (u_b * math.pi * d**2 / 4.0) - 1.0)
    order = fitted_order(hs, errs)
    assert order >= 1.5, f"pipe order {order:.2f}, L2 errors {errs}"
    ratio, flow = results[40]
    assert abs(ratio - 1.0) < 0.02, f"pressure gradient {ratio:.4f} of 32 mu U_b / D^2"
    assert abs(flow) < 1e-10


def test_scene_file_poiseuille_runs_as_written(scenes_dir):
    """The contract's scene at its own resolution (D/dx = 40) for a few steps."""
    scene = Scene.from_file(scenes_dir / "poiseuille.toml", ["run.steps=20"])
    sim = Simulation(scene)
    sim.run_steps(20)
    assert abs(sim.flow_rate() / (0.2 * math.pi * 2.5e-3**2) - 1.0) < 1e-10
    assert pipe_error(sim) < 0.01


@pytest.mark.parametrize("axis", ["y", "z"])
def test_plane_channel(axis):
    """Box with walls at the two faces of one axis: plane Poiseuille, u = 6 U_b eta (1 - eta),
    -dp/dx = 12 mu U_b / H^2; the walls sit on cell faces (mirrored ghosts)."""
    h, nu, u_b = 1e-3, 1e-6, 1e-3
    a = " yz".index(axis)
    hs, errs, ratio, flow = [], [], 0.0, 0.0
    for cells in (8, 16, 32):
        size = [4 * h / cells] * 3
        size[a] = h
        scene = Scene.model_validate({
            "fluid": {"density": 1000.0, "kinematic_viscosity": nu},
            "domain": {"kind": "box", "size": size, "walls": [f"{axis}-", f"{axis}+"]},
            "flow": {"bulk_velocity": u_b}, "gravity": [0, 0, 0],
            "numerics": {"dx": h / cells, "cfl": 0.5}, "run": {"t_end": 5.0},
        })
        sim = settle_plug(scene, relative_change=1e-9)
        eta = sim.grid.coordinates(0, a)[1:-1] / h
        exact = 6.0 * u_b * eta * (1.0 - eta)
        profile = sim.u[1:-1, 1:-1, 1:-1].mean(axis=(0, 2) if a == 1 else (0, 1))
        errs.append(float(np.sqrt(np.mean((profile - exact) ** 2)) / u_b))
        hs.append(sim.grid.dx)
        ratio = sim.pressure_gradient() / (-12.0 * 1000.0 * nu * u_b / h**2)
        flow = sim.flow_rate() / (u_b * h * size[3 - a]) - 1.0
    order = fitted_order(hs, errs)
    assert order >= 1.5, f"channel order {order:.2f}, L2 errors {errs}"
    assert abs(ratio - 1.0) < 0.02, f"pressure gradient {ratio:.4f} of 12 mu U_b / H^2"
    assert abs(flow) < 1e-10
