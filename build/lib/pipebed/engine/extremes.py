"""Scenes at the edges of the solver's range, and the check that a run of one stayed sound.

A run is *sound* when, every step, the fields and particles stay finite, the flow rate is held
(pipe flow), no particle moves faster than ``SPEED_FACTOR`` times the scene's velocity scale, no
particle's centre leaves the domain, and no overlap grows past ``MAX_OVERLAP`` of a diameter
(the soft-sphere overlap scales with the impact speed times the contact time N dt; an adapted
time step keeps it near ``engine.scene.CONTACT_OVERLAP`` at the settling speed).
A scene that cannot run soundly is refused by ``Scene`` validation, with a message naming the
key and what to change. ``tests/test_stability.py`` runs these cases on small grids,
``benchmarks/tradeoff.py`` at a larger size.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from .contacts import max_overlaps
from .scene import Scene, format_errors
from .simulation import Simulation

SPEED_FACTOR = 20.0
MAX_OVERLAP = 0.1
REACH_TOLERANCE = 1.0
FLOW_RATE_TOLERANCE = 1e-10


@dataclass
class Soundness:
    """What a run did, step by step, measured against the bounds above."""

    steps: int
    finite: bool
    flow_rate_error: float
    """Largest |Q / Q_target - 1| over the steps (NaN without a pipe flow)."""
    max_speed_ratio: float
    """Largest particle speed over the scene's velocity scale (``Derived.velocity_scale``)."""
    max_overlap: float
    """Largest particle-particle or particle-wall overlap over the diameter."""
    max_reach: float
    """Largest distance of a particle's centre from the pipe axis over the pipe radius (pipe),
    or from the box's centre over the half-size (box): below 1 while it is inside (how far its
    surface enters the wall is in ``max_overlap``)."""

    def problems(self) -> list[str]:
        out = []
        if not self.finite:
            out.append("non-finite particle state")
        if self.flow_rate_error > FLOW_RATE_TOLERANCE:
            out.append(f"flow rate off by {self.flow_rate_error:.1e}")
        if self.max_speed_ratio > SPEED_FACTOR:
            out.append(f"a particle reached {self.max_speed_ratio:.1f} x the velocity scale")
        if self.max_overlap > MAX_OVERLAP:
            out.append(f"overlap reached {self.max_overlap:.3f} of a diameter")
        if self.max_reach > REACH_TOLERANCE:
            out.append(f"a particle left the domain (reach {self.max_reach:.3f})")
        return out


def run_soundly(scene: Scene, steps: int) -> tuple[Simulation, Soundness]:
    """Runs ``steps`` steps of ``scene`` and measures its soundness (module docstring)."""
    sim = Simulation(scene)
    scale = sim.derived.velocity_scale
    target = None
    if scene.flow is not None and scene.domain.kind == "pipe":
        target = scene.flow.bulk_velocity * math.pi * scene.domain.diameter**2 / 4.0
    flow_error = math.nan if target is None else 0.0
    speed = overlap = reach = 0.0
    finite = True
    for _ in range(steps):
        sim.step()
        if target is not None:
            flow_error = max(flow_error, abs(sim.flow_rate() / target - 1.0))
        pt = sim.particles
        if pt is None or not len(pt):
            continue
        finite &= bool(np.isfinite(pt.position).all() and np.isfinite(pt.velocity).all())
        speed = max(speed, float(np.linalg.norm(pt.velocity, axis=1).max()) / scale)
        if sim.contacts is not None:
            c = sim.contacts
            overlap = max(overlap, *max_overlaps(pt, c.state, c.geometry, c.params))
        reach = max(reach, _reach(sim))
    return sim, Soundness(steps, finite, flow_error, speed, overlap, reach)


def _reach(sim: Simulation) -> float:
    pt = sim.particles
    if sim.wall is not None:
        cy, cz = sim.wall.centre
        r = np.hypot(pt.position[:, 1] - cy, pt.position[:, 2] - cz)
        return float(r.max() / sim.wall.radius)
    half = np.asarray(sim.grid.lengths) / 2.0
    return float((np.abs(pt.position - half) / half).max())


# ---- the scenes ------------------------------------------------------------------------------
def sphere_in_box(density_ratio: float, *, cells: float = 8, kind: str = "box",
                  flow: float | None = None,
                  gravity: tuple[float, float, float] = (0.0, 0.0, -9.81),
                  velocity: tuple[float, float, float] = (0.0, 0.0, 0.0),
                  spin: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> dict[str, Any]:
    """One sphere (d = 1 mm) in the middle of a 3 x 3 x 4 mm box of a viscous liquid
    (nu = 1e-4 m2/s), closed on all sides (``kind="box"``) or periodic."""
    size = [3e-3, 3e-3, 4e-3]
    domain: dict[str, Any] = {"kind": kind, "size": size}
    if kind == "box":
        domain["walls"] = ["x-", "x+", "y-", "y+", "z-", "z+"]
    data: dict[str, Any] = {
        "name": "sphere", "domain": domain, "gravity": list(gravity),
        "fluid": {"density": 1000.0, "kinematic_viscosity": 1e-4},
        "species": [{"name": "s", "diameter": 1e-3, "density": 1000.0 * density_ratio}],
        "particles": [{"species": "s", "position": [0.5 * x for x in size],
                       "velocity": list(velocity), "angular_velocity": list(spin)}],
        "collisions": {"enabled": False},
        "numerics": {"cells_per_diameter": cells},
        "run": {"steps": 100000},
    }
    if flow is not None:
        data["flow"] = {"bulk_velocity": flow}
    return data


def _case1(scenes: Path, cells: float, steps: int, extra: list[str]) -> Scene:
    return Scene.from_file(scenes / "case1.toml", [f"numerics.cells_per_diameter={cells}",
                                                   f"run.steps={steps}"] + extra)


def touching(scenes: Path, cells: float, steps: int) -> Scene:
    """Three spheres in contact with each other and with the pipe wall at the start."""
    d, r_pipe, c = 1e-3, 2.5e-3, 3e-3
    z_wall = c - r_pipe + d / 2.0
    particles = [
        {"species": "large", "position": [5e-3, c, z_wall]},
        {"species": "large", "position": [5e-3 + d, c, z_wall]},
        {"species": "large", "position": [5e-3 + d / 2.0, c, z_wall + d * math.sqrt(3) / 2]},
    ]
    return Scene.model_validate({
        **_case1(scenes, cells, steps, []).model_dump(exclude_none=True),
        "species": [{"name": "large", "diameter": d, "density": 2500.0}],
        "particles": particles,
    })


def adapted_time_step(scenes: Path, cells: float, steps: int) -> Scene:
    """CFL 1.6 (near the RK3 limit sqrt 3), the time step adapted to the flow every step."""
    data = _case1(scenes, cells, steps, []).model_dump(exclude_none=True)
    data["numerics"] = {"cells_per_diameter": cells, "cfl": 1.6}
    return Scene.model_validate(data)


SceneBuilder = Callable[[Path, float, int], Scene]
CASES: dict[str, SceneBuilder] = {
    "case 1 at 4 cells per d": lambda s, c, n: _case1(s, 4, n, []),
    "case 1 at 6 cells per d": lambda s, c, n: _case1(s, 6, n, []),
    "case 3 at 4 cells per d": lambda s, c, n: Scene.from_file(
        s / "case3.toml", ["numerics.cells_per_diameter=4"]),
    "case 3 at 6 cells per d": lambda s, c, n: Scene.from_file(
        s / "case3.toml", ["numerics.cells_per_diameter=6"]),
    "Shields 0.5 (rho_p/rho_f 1.42, Re_b 131)": lambda s, c, n: _case1(s, c, n, [
        "species.0.density=1420.0", "fluid.kinematic_viscosity=7e-6"]),
    "Shields 0.005 (rho_p/rho_f 7.0)": lambda s, c, n: _case1(s, c, n, [
        "species.0.density=7000.0", "fluid.kinematic_viscosity=1e-6"]),
    "rho_p/rho_f 1.06 in pipe flow": lambda s, c, n: _case1(s, c, n, [
        "species.0.density=1060.0"]),
    "Re_b 2000": lambda s, c, n: Scene.from_file(s / "case2.toml", [
        f"numerics.cells_per_diameter={c}", f"run.steps={n}", "flow.bulk_velocity=0.4",
        f"numerics.dt={6e-5 * 6 / c}"]),
    "settled bed (contact-packed, 25 %)": lambda s, c, n: _case1(s, c, n, [
        'run.initial="settled"', "species.0.volume_fraction=0.25"]),
    "touching each other and the wall": touching,
    "dt 1e-3 s beyond the limit": lambda s, c, n: _case1(s, c, n, ["numerics.dt=1e-3"]),
    "CFL 1.6, adapted": adapted_time_step,
    **{f"rho_p/rho_f {r:g}, settling in a box": (
        lambda s, c, n, r=r: Scene.model_validate(sphere_in_box(r, cells=c)))
       for r in (0.5, 1.0, 1.05, 2.5, 10.0, 100.0)},
}
"""The extremes of issue 8, by name: builders of the scene at ``cells`` per diameter (where the
case does not fix its own resolution) for ``steps`` steps."""


def measure(case: str, scenes: Path, cells: float, steps: int) -> dict[str, Any]:
    """The outcome of one case: refused (with the message), or run and measured."""
    t0 = time.perf_counter()
    try:
        scene = CASES[case](scenes, cells, steps)
    except ValidationError as err:
        return {"refused": True, "message": "; ".join(format_errors(err)),
                "wall_s": time.perf_counter() - t0}
    _, sound = run_soundly(scene, steps)
    return {"refused": False, **asdict(sound), "problems": sound.problems()}
