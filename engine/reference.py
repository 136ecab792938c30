"""Reference problems with known answers (shared/reference/validation.md), shared by the tests,
the validation scripts under benchmarks/ and the speed-accuracy study.

Each function builds a scene, runs it and returns measured errors; none of them asserts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .pressure import divergence
from .scene import Scene
from .simulation import Simulation


def two_grains(name: str = "two-grains", *, run: dict | None = None,
               numerics: dict | None = None, flow: dict | None = None) -> dict:
    """The smallest scene with particles, contacts and a flow (a scene document, for smoke
    tests, the store and service benchmarks): a triply periodic box of 12^3 cells (1.5 mm,
    twice the contact search distance of two 0.5 mm grains at dx = 0.125 mm), two sand grains
    and a bulk flow of 1 cm/s; ``run``, ``numerics``, ``flow`` entries replace the defaults (a
    fixed ``dt`` replaces the CFL number)."""
    return {
        "name": name,
        "fluid": {"density": 1000.0, "kinematic_viscosity": 1.0e-6},
        "domain": {"kind": "periodic", "size": [1.5e-3, 1.5e-3, 1.5e-3]},
        "flow": {"bulk_velocity": 0.01} | (flow or {}),
        "species": [{"name": "grain", "diameter": 5.0e-4, "density": 2500.0}],
        "particles": [{"species": "grain", "position": [2.5e-4, 5.0e-4, 5.0e-4]},
                      {"species": "grain", "position": [7.5e-4, 5.0e-4, 4.0e-4]}],
        "numerics": {"dx": 1.25e-4, "particle_substeps": 5}
        | ({} if "dt" in (numerics or {}) else {"cfl": 0.5}) | (numerics or {}),
        "run": {"steps": 200} | (run or {}),
    }


def fitted_order(h: list[float], err: list[float]) -> float:
    """Least-squares slope of log(err) against log(h)."""
    return float(np.polyfit(np.log(h), np.log(err), 1)[0])


@dataclass(frozen=True)
class TaylorGreen:
    dx: float
    dt: float
    error: float
    max_divergence: float
    u: np.ndarray


def taylor_green(n: int, nu: float, t_end: float, dt: float, amplitude: float = 1e-6
                 ) -> TaylorGreen:
    """Low-Reynolds Taylor-Green vortex in a 2 pi periodic box, u = U sin x cos y cos z,
    v = -U cos x sin y cos z, w = 0, decaying as exp(-3 nu t). Returns the max error of u
    relative to U and the largest |div u| dx / U after any step."""
    length = 2.0 * math.pi
    scene = Scene.model_validate({
        "fluid": {"density": 1.0, "kinematic_viscosity": nu},
        "domain": {"kind": "periodic", "size": [length] * 3},
        "gravity": [0.0, 0.0, 0.0],
        "numerics": {"dx": length / n, "dt": dt},
        "run": {"t_end": t_end},
    })
    sim = Simulation(scene)
    g = sim.grid
    x, y, z = np.meshgrid(*[g.coordinates(0, a) for a in range(3)], indexing="ij")
    sim.u[:] = amplitude * np.sin(x) * np.cos(y) * np.cos(z)
    exact_shape = np.sin(x) * np.cos(y) * np.cos(z)
    x, y, z = np.meshgrid(*[g.coordinates(1, a) for a in range(3)], indexing="ij")
    sim.v[:] = -amplitude * np.cos(x) * np.sin(y) * np.cos(z)
    div = np.zeros(g.shape)
    worst = 0.0
    while sim.proceed():
        sim.step()
        divergence(sim.u, sim.v, sim.w, g.dx, 1.0, div)
        worst = max(worst, float(np.abs(div).max() * g.dx / amplitude))
    exact = amplitude * exact_shape * math.exp(-3.0 * nu * sim.t)
    inner = (slice(1, -1),) * 3
    err = float(np.abs(sim.u[inner] - exact[inner]).max() / amplitude)
    return TaylorGreen(g.dx, dt, err, worst, sim.u.copy())


def settle_plug(scene: Scene, relative_change: float = 1e-7, check_every: int = 100
                ) -> Simulation:
    """Start from a uniform plug at the bulk velocity and run until the velocity changes by
    less than ``relative_change`` (of U_b) over ``check_every`` steps."""
    sim = Simulation(scene)
    sim.u[:] = scene.flow.bulk_velocity
    sim.step()
    prev = sim.u.copy()
    while sim.proceed():
        sim.run_steps(check_every)
        change = np.abs(sim.u - prev).max() / abs(scene.flow.bulk_velocity)
        prev[:] = sim.u
        if change < relative_change:
            return sim
    raise RuntimeError(f"no steady state by t = {sim.t}: change {change:.2e}")


@dataclass(frozen=True)
class PipeResult:
    cells_per_diameter: float
    l2_error: float
    pressure_gradient_ratio: float
    flow_rate_error: float
    steps: int


def pipe_profile_error(sim: Simulation) -> float:
    """L2 error of the x-averaged axial velocity at the fluid points against
    u = 2 U_b (1 - (r/R)^2), relative to U_b."""
    g, wall = sim.grid, sim.wall
    pts = wall.points[0]
    y = g.coordinates(0, 1)[pts.fluid_j] - wall.centre[0]
    z = g.coordinates(0, 2)[pts.fluid_k] - wall.centre[1]
    u_b = sim.scene.flow.bulk_velocity
    exact = 2.0 * u_b * (1.0 - (y**2 + z**2) / wall.radius**2)
    numeric = sim.u[1:-1][:, pts.fluid_j, pts.fluid_k].mean(axis=0)
    return float(np.sqrt(np.mean((numeric - exact) ** 2)) / u_b)


def poiseuille_pipe(base: Scene, cells_per_diameter: float, relative_change: float = 1e-7
                    ) -> PipeResult:
    """Steady laminar pipe flow of ``base`` (a particle-free pipe scene) at D/dx cells."""
    d = base.domain.diameter
    dx = d / cells_per_diameter
    data = base.model_dump(exclude_none=True)
    data["numerics"] = {k: v for k, v in data.get("numerics", {}).items()
                        if k not in ("dx", "cells_per_diameter")} | {"dx": dx}
    data["domain"]["length"] = 2 * dx
    data["run"] = {"t_end": 50.0 * (d / 2) ** 2 / base.fluid.kinematic_viscosity}
    scene = Scene.model_validate(data)
    sim = settle_plug(scene, relative_change)
    mu = scene.fluid.dynamic_viscosity
    u_b = scene.flow.bulk_velocity
    return PipeResult(
        cells_per_diameter=d / sim.grid.dx,
        l2_error=pipe_profile_error(sim),
        pressure_gradient_ratio=sim.pressure_gradient() / (-32.0 * mu * u_b / d**2),
        flow_rate_error=sim.flow_rate() / (u_b * math.pi * d**2 / 4.0) - 1.0,
        steps=sim.step_count,
    )


@dataclass(frozen=True)
class ChannelResult:
    cells: int
    l2_error: float
    pressure_gradient_ratio: float
    flow_rate_error: float


def plane_channel(axis: str, cells: int, height: float = 1e-3, nu: float = 1e-6,
                  u_b: float = 1e-3) -> ChannelResult:
    """Plane Poiseuille flow between box walls at the two faces of ``axis`` ("y" or "z"):
    u = 6 U_b eta (1 - eta), -dp/dx = 12 mu U_b / H^2."""
    a = " yz".index(axis)
    size = [4 * height / cells] * 3
    size[a] = height
    scene = Scene.model_validate({
        "fluid": {"density": 1000.0, "kinematic_viscosity": nu},
        "domain": {"kind": "box", "size": size, "walls": [f"{axis}-", f"{axis}+"]},
        "flow": {"bulk_velocity": u_b}, "gravity": [0, 0, 0],
        "numerics": {"dx": height / cells, "cfl": 0.5},
        "run": {"t_end": 20.0 * height**2 / nu},
    })
    sim = settle_plug(scene, relative_change=1e-9)
    eta = sim.grid.coordinates(0, a)[1:-1] / height
    exact = 6.0 * u_b * eta * (1.0 - eta)
    profile = sim.u[1:-1, 1:-1, 1:-1].mean(axis=(0, 2) if a == 1 else (0, 1))
    return ChannelResult(
        cells=cells,
        l2_error=float(np.sqrt(np.mean((profile - exact) ** 2)) / u_b),
        pressure_gradient_ratio=sim.pressure_gradient() / (-12.0 * 1000.0 * nu * u_b
                                                           / height**2),
        flow_rate_error=sim.flow_rate() / (u_b * height * size[3 - a]) - 1.0,
    )


ZICK_HOMSY_K = {0.027: 2.008, 0.064: 2.810, 0.125: 4.292}
"""Zick & Homsy (1982), table 2: K = F / (6 pi mu a U) of a simple cubic array of spheres."""


@dataclass(frozen=True)
class StokesArrayResult:
    cells_per_diameter: float
    drag_coefficient: float
    steps: int


def stokes_array_drag(base: Scene, cells_per_diameter: float, overrides: list[str] | None = None,
                      tolerance: float = 1e-5, max_steps: int = 20000) -> StokesArrayResult:
    """K = F_x / (6 pi mu a U) of the fixed sphere of ``base`` (scenes/stokes_array.toml),
    U the superficial velocity (the bulk velocity over the whole box), run until K changes by
    less than ``tolerance`` (relative) over 25 steps."""
    data = base.model_dump(exclude_none=True)
    data["numerics"] = {k: v for k, v in data.get("numerics", {}).items() if k != "dx"}
    data["numerics"]["cells_per_diameter"] = cells_per_diameter
    data["run"] = {"steps": max_steps}
    from .scene import apply_overrides

    scene = Scene.model_validate(apply_overrides(data, overrides or []))
    sim = Simulation(scene)
    mu = scene.fluid.dynamic_viscosity
    a = scene.species[0].diameter / 2.0
    u_s = scene.flow.bulk_velocity
    k_old = math.inf
    k = math.nan
    while sim.proceed():
        sim.run_steps(25)
        k = sim.particle_model.hydrodynamic_force[0, 0] / (6.0 * math.pi * mu * a * u_s)
        if abs(k - k_old) < tolerance * abs(k):
            break
        k_old = k
    return StokesArrayResult(scene.species[0].diameter / sim.grid.dx, float(k), sim.step_count)


def brenner_wall(h: float, a: float, terms: int = 400) -> float:
    """F / (6 pi mu a U) of a sphere of radius a moving normally towards a plane wall at gap h in
    Stokes flow (Brenner 1961, the exact bispherical series; near contact a / h + (1/5) ln(a / h)
    + 0.97, eq. (19))."""
    al = math.acosh((a + h) / a)
    s = 0.0
    for n in range(1, terms + 1):
        k = 2 * n + 1
        num = 2.0 * math.sinh(k * al) + k * math.sinh(2.0 * al)
        den = 4.0 * math.sinh((n + 0.5) * al) ** 2 - (k * math.sinh(al)) ** 2
        term = n * (n + 1) / ((2 * n - 1) * (2 * n + 3)) * (num / den - 1.0)
        s += term
        if abs(term) < 1e-14 * abs(s):
            break
    return 4.0 / 3.0 * math.sinh(al) * s


def brenner_free_surface(h: float, a: float, terms: int = 400) -> float:
    """F / (6 pi mu a U) of a sphere moving normally towards a flat free surface at gap h
    (Brenner 1961). Two equal spheres approaching each other, each at U, have this plane of
    symmetry at gap h = (their gap) / 2: near contact it tends to Jeffrey & Onishi's
    a / (4 h) = (1/2) a / (their gap) per unit U, i.e. (18') in the relative velocity 2 U."""
    al = math.acosh((a + h) / a)
    s = 0.0
    for n in range(1, terms + 1):
        k = 2 * n + 1
        num = 4.0 * math.cosh((n + 0.5) * al) ** 2 + (k * math.sinh(al)) ** 2
        den = 2.0 * math.sinh(k * al) - k * math.sinh(2.0 * al)
        term = n * (n + 1) / ((2 * n - 1) * (2 * n + 3)) * (num / den - 1.0)
        s += term
        if abs(term) < 1e-14 * abs(s):
            break
    return 4.0 / 3.0 * math.sinh(al) * s


@dataclass(frozen=True)
class Squeeze:
    """A resolved approach at constant velocity: per fluid step the mid-step gap (m), the resolved
    IBM force and the engine's lubrication force at that gap (the contact kernel with the
    simulation's own ``ContactParams``; zero with lubrication off), both resisting the approach
    of sphere 0 (N)."""

    case: str
    cells: float
    reynolds: float
    grid: tuple[int, int, int]
    dx: float
    mu: float
    radius: float
    speed: float
    """Relative approach velocity U (m/s)."""
    gap: np.ndarray
    force_ibm: np.ndarray
    force_lub: np.ndarray

    def exact(self, h: np.ndarray) -> np.ndarray:
        """The Stokes force at gaps h in an unbounded fluid: Brenner's wall series, or for the
        pair (each sphere at U / 2) the free-surface series at h / 2 (N)."""
        a, scale = self.radius, 6.0 * math.pi * self.mu * self.radius * self.speed
        if self.case == "wall":
            return scale * np.array([brenner_wall(float(x), a) for x in h])
        return 0.5 * scale * np.array([brenner_free_surface(0.5 * float(x), a) for x in h])


def squeeze_approach(case: str, cells: float, reynolds: float = 1.0, width: float = 3.0,
                     length: float | None = None, gap0: float = 1.4, gap_end: float = 5e-4,
                     diameter: float = 1e-3, nu: float = 1e-4) -> Squeeze:
    """Drives a sphere at the constant velocity U = Re nu / d from gap ``gap0`` d down to
    ``gap_end`` d (the last step ends above it) with the real engine, recording F(h)
    (``Squeeze``).

    ``case`` "wall": a box periodic in x, y (``width`` d), walls at z = 0 and ``length`` d (3.5),
    the sphere moving down. "pair": a triply periodic box ``length`` d (4.5) along x, ``width`` d
    across, two spheres moving towards each other at U / 2. No gravity; the spheres are 10^5
    times denser than the fluid and their velocities are reset to the prescribed ones before
    every step, so the motion is prescribed whatever the fluid and the lubrication do."""
    length = length if length is not None else (3.5 if case == "wall" else 4.5)
    d, speed = diameter, reynolds * nu / diameter
    w = width * d
    if case == "wall":
        domain = {"kind": "box", "size": [w, w, length * d], "walls": ["z-", "z+"]}
        placed = [([w / 2, w / 2, 0.5 * d + gap0 * d], [0.0, 0.0, -speed])]
    elif case == "pair":
        c, off = 0.5 * length * d, 0.5 * (gap0 + 1.0) * d
        domain = {"kind": "periodic", "size": [length * d, w, w]}
        placed = [([c - off, w / 2, w / 2], [0.5 * speed, 0.0, 0.0]),
                  ([c + off, w / 2, w / 2], [-0.5 * speed, 0.0, 0.0])]
    else:
        raise ValueError(f"unknown case {case!r}")
    scene = Scene.model_validate({
        "name": f"squeeze_{case}", "gravity": [0.0, 0.0, 0.0],
        "fluid": {"density": 1000.0, "kinematic_viscosity": nu}, "domain": domain,
        "species": [{"name": "s", "diameter": d, "density": 1e8}],
        "particles": [{"species": "s", "position": x, "velocity": v} for x, v in placed],
        "numerics": {"cells_per_diameter": cells, "cfl": 0.5, "particle_substeps": 1},
        "run": {"t_end": 1e3},
    })
    from .contacts import ContactState, advance

    sim = Simulation(scene)
    p = sim.particles
    velocity = p.velocity.copy()
    axis = 2 if case == "wall" else 0
    sign = -1.0 if case == "wall" else 1.0  # direction of motion of sphere 0
    probe = p.copy()

    def gap() -> float:
        if case == "wall":
            return float(p.position[0, 2]) - 0.5 * d
        return float(p.position[1, 0] - p.position[0, 0]) - d

    gaps, f_ibm, f_lub = [], [], []
    while (g0 := gap()) - speed * sim.time_step() >= gap_end * d:  # the step ends above it
        start = p.position.copy()
        p.velocity[:] = velocity
        p.angular_velocity[:] = 0.0
        sim.step()
        gaps.append(0.5 * (g0 + gap()))
        f_ibm.append(-sign * float(sim.particle_model.hydrodynamic_force[0, axis]))
        probe.position[:] = 0.5 * (start + p.position)
        probe.velocity[:] = velocity
        probe.angular_velocity[:] = 0.0
        state = ContactState()
        c = sim.contacts
        advance(probe, state, c.geometry, c.params, None, None, 1e-18, 1)
        f_lub.append(-sign * float(state.force[0, axis]))
    return Squeeze(case=case, cells=cells, reynolds=reynolds, grid=sim.derived.grid,
                   dx=sim.grid.dx, mu=1000.0 * nu, radius=0.5 * d, speed=speed,
                   gap=np.array(gaps), force_ibm=np.array(f_ibm), force_lub=np.array(f_lub))
