"""The numbers that follow from a scene: grid, dx, dt and its limits, Re_b, Shields numbers,
counts, markers, memory, output and an estimate of the wall time (``Scene.derived()``,
``pipebed check``).

The cost model's constants (ns per cell and step, bytes per cell, ...) are measured figures;
docs/performance.md says on which machine.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

from .domain import Domain as GridDomain
from .markers import marker_count
from .scene import (
    CFL_LIMIT,
    CONTACT_OVERLAP,
    DEFAULT_FIDELITY,
    DEFAULT_PRECISION,
    VISCOUS_LIMIT,
    Fluid,
    Run,
    Scene,
    Species,
)
from .series import PARTICLE_ARRAYS

NS_PER_CELL_STEP = 100.0
"""Fluid cost per cell and step, one thread, for estimates. This and the two constants below are
the least-squares fit of ``benchmarks/fit_cost_model.py --cells 8 12 16`` (case 3's variants,
2026-12-15 21:51 UTC, idle 2-core machine, docs/performance.md): the estimates of those runs
fall within 0.83-1.20 of the measured step times (0.94-1.10 for case 1, which the fit did not
see)."""
NS_PER_MARKER_STEP = 1900.0
"""IBM cost per marker and step, one thread: interpolation, forcing and spreading of three
stages, and the internal integrals (30)-(33), which grow with the spheres' volume."""
NS_PER_PARTICLE_SUBSTEP = 150.0
"""Contact cost per particle and sub-step, one thread (linear in the number of particles:
docs/performance_contacts.md)."""
ARRAYS_PER_CELL = 24
"""Fluid arrays of grid size (velocities, pressure, RK3 stores, scratch), for the memory."""
CELL_COST = {"float64": 1.0, "float32": 0.9}
"""The fluid's cost per cell relative to float64: float32 stepped the particle-free pipe of
96 x 96 x 320 in 0.88-0.91 of the time (``benchmarks/bench_precision.py``, docs/tradeoff.md)."""
BYTES_PER_CELL = 8 * ARRAYS_PER_CELL
"""Memory of the fluid per cell in float64 (``numerics.precision``: half in float32)."""
BYTES_PER_MARKER = 470
"""Memory per IBM marker (positions, weights, stencils; measured by the hardening review)."""
BYTES_PER_PARTICLE = 8 * 64
@dataclass(frozen=True)
class Derived:
    """Numbers that follow from a scene (computed once, shown by ``pipebed check``)."""

    fidelity: str
    precision: str
    """The fluid fields' floating-point type (``numerics.precision``)."""
    dx: float
    grid: tuple[int, int, int]
    lengths: tuple[float, float, float]
    domain: GridDomain
    """The domain on this grid (engine/domain.py): what grid, walls, statistics and store read."""
    cells_per_diameter: float | None
    dt: float
    dt_mode: str
    dt_advective_limit: float
    dt_viscous_limit: float
    dt_contact_limit: float
    """dt at which impacts overlap CONTACT_OVERLAP of a diameter (inf without collisions)."""
    velocity_scale: float
    cfl: float
    viscous_number: float
    reynolds_bulk: float | None
    shields: dict[str, float]
    counts_random: dict[str, int]
    counts_placed: dict[str, int]
    particle_substeps: int
    forcing_iterations: int
    marker_retraction: float
    markers: dict[str, int]
    n_steps: int
    """Steps to the end at the largest time step (an estimate when dt adapts to the CFL)."""
    t_end: float
    """Simulated time at the end (an estimate when only run.steps is given and dt adapts)."""
    step_limit: int | None
    """run.steps as given: the run stops after that many steps."""
    time_limit: float | None
    """The earlier of run.t_end and run.t_star_end as given: the run stops at that time."""
    memory_bytes: int
    estimated_wall_s: float
    output_bytes: int
    """Upper bound of the store's size (uncompressed frames, field snapshots, checkpoints)."""
    models: list[str] = field(default_factory=list)

    @cached_property
    def n_cells(self) -> int:
        return math.prod(self.grid)

    @property
    def n_particles(self) -> int:
        return sum(self.counts_random.values()) + sum(self.counts_placed.values())

    def as_dict(self) -> dict[str, Any]:
        out = {k: getattr(self, k) for k in self.__dataclass_fields__}
        out["domain"] = self.domain.to_attrs()
        out["n_cells"] = self.n_cells
        out["n_particles"] = self.n_particles
        return out


def _terminal_velocity(s: Species, fluid: Fluid, g: float) -> float:
    """Settling speed from Schiller & Naumann drag, by fixed-point iteration (velocity scale)."""
    if g == 0.0 or s.density == fluid.density:
        return 0.0
    nu = fluid.kinematic_viscosity
    buoyant = abs(s.density / fluid.density - 1.0) * g
    v = buoyant * s.diameter**2 / (18.0 * nu)
    for _ in range(50):
        re = v * s.diameter / nu
        v = buoyant * s.diameter**2 / (18.0 * nu * (1.0 + 0.15 * re**0.687))
    return v


def _contact_time_step(scene: Scene, g: float) -> float:
    """Largest dt for which a sphere hitting a wall or another sphere at its impact speed u_i
    (its terminal velocity, or the speed it is placed with) overlaps less than
    CONTACT_OVERLAP d: a linear spring of (21) stops it within delta = u_i T_c / pi, T_c = N dt,
    so dt <= pi CONTACT_OVERLAP d / (N u_i), the smallest over the species (inf without
    collisions)."""
    if not scene.collisions.enabled or not scene.species:
        return math.inf
    placed_speed: dict[str, float] = {}
    for p in scene.particles:
        placed_speed[p.species] = max(placed_speed.get(p.species, 0.0),
                                      float(np.linalg.norm(p.velocity)))
    worst = math.inf
    for s in scene.species:
        u_i = max(_terminal_velocity(s, scene.fluid, g), placed_speed.get(s.name, 0.0))
        if u_i > 0.0:
            worst = min(worst, s.diameter / u_i)
    return math.pi * CONTACT_OVERLAP * worst / scene.collisions.stretch_steps


def grid_of(scene: Scene) -> tuple[float, tuple[int, int, int], tuple[float, float, float]]:
    """dx, the grid and its lengths. dx is set by the cross-section (y): the pipe box or the box
    side fits a whole number of cells; the other directions take the nearest whole number of
    cells of that dx."""
    num = scene.numerics
    d_max = max((s.diameter for s in scene.species), default=None)
    if num.dx is not None:
        dx_req = num.dx
    elif d_max is not None:
        dx_req = d_max / (num.cells_per_diameter or num.preset.cells_per_diameter)
    else:
        dx_req = scene.reference_length / 32.0
    size = scene.size
    ny = max(1, round(size[1] / dx_req))
    dx = size[1] / ny
    grid = (max(1, round(size[0] / dx)), ny, max(1, round(size[2] / dx)))
    return dx, grid, (grid[0] * dx, grid[1] * dx, grid[2] * dx)


def _velocity_scale(scene: Scene, g: float) -> float:
    """The fastest velocity expected: the flow's peak (2 U_b in a pipe, 1.5 U_b between
    walls), the settling speed, or a hand-placed particle's surface speed."""
    u_b = scene.flow.bulk_velocity if scene.flow else 0.0
    peak = {"pipe": 2.0, "box": 1.5, "periodic": 1.0}[scene.domain.kind]
    if scene.domain.kind == "box" and not {"y-", "y+", "z-", "z+"} & set(scene.domain.walls):
        peak = 1.0
    u_settle = max((_terminal_velocity(s, scene.fluid, g) for s in scene.species), default=0.0)
    radius = {s.name: s.diameter / 2.0 for s in scene.species}
    u_hand = max((float(np.linalg.norm(p.velocity))
                  + float(np.linalg.norm(p.angular_velocity)) * radius.get(p.species, 0.0)
                  for p in scene.particles), default=0.0)
    return max(peak * abs(u_b), u_settle, u_hand, 1e-12)


def _time_step(scene: Scene, dx: float, velocity_scale: float, dt_visc: float,
               dt_contact: float) -> tuple[float, str]:
    """The time step and how it was chosen: the scene's, or its CFL's capped by the viscous
    and the contact limits."""
    num = scene.numerics
    if num.dt is not None:
        return num.dt, "fixed"
    cfl = num.cfl if num.cfl is not None else num.preset.cfl
    dt = min(cfl * dx / velocity_scale, 0.9 * dt_visc)
    dt_mode = f"cfl {cfl} (adapted to the velocity every step)"
    if dt_contact < dt:
        dt = dt_contact
        dt_mode += (f", at most {dt:.3e} s so that impacts overlap below "
                    f"{CONTACT_OVERLAP:g} d (N dt is the contact time)")
    return dt, dt_mode


def _end(scene: Scene, dt: float) -> tuple[int, float, float | None]:
    """Steps, end time and time limit: the first reached of t_end, t_star_end and steps."""
    u_b = scene.flow.bulk_velocity if scene.flow else 0.0
    t_candidates = []
    if scene.run.t_end is not None:
        t_candidates.append(scene.run.t_end)
    if scene.run.t_star_end is not None and u_b != 0.0:
        t_candidates.append(scene.run.t_star_end * scene.reference_length / abs(u_b))
    steps_candidates = [math.ceil(t / dt - 1e-9) for t in t_candidates]
    if scene.run.steps is not None:
        steps_candidates.append(scene.run.steps)
    n_steps = min(steps_candidates)
    t_end = min(t_candidates + [n_steps * dt]) if t_candidates else n_steps * dt
    return n_steps, t_end, min(t_candidates) if t_candidates else None


def _models(scene: Scene, n_particles: int) -> list[str]:
    """The models a scene runs (the store's ``models`` attribute)."""
    models = ["fluid"]
    if scene.domain.kind == "pipe":
        models.append("pipe_wall")
    if scene.domain.kind == "box" and scene.domain.walls:
        models.append("box_walls")
    if scene.flow is not None:
        models.append("flow_rate_control")
    if n_particles:
        models.append("ibm")
        if scene.collisions.enabled:
            models.append("wall_contacts")
            if n_particles > 1:
                models.append("particle_contacts")
            if scene.collisions.lubrication:
                models.append("lubrication")
    return models


def _shields(scene: Scene, g: float) -> dict[str, float]:
    """Each species' Shields number on the laminar pipe wall's shear stress 8 mu U_b / D."""
    u_b = scene.flow.bulk_velocity if scene.flow else 0.0
    shields = {}
    if scene.domain.kind == "pipe" and u_b != 0.0:
        tau_w = 8.0 * scene.fluid.dynamic_viscosity * abs(u_b) / scene.domain.diameter
        for s in scene.species:
            dens = abs(s.density - scene.fluid.density) * g * s.diameter
            shields[s.name] = tau_w / dens if dens > 0 else math.inf
    return shields


def derive(scene: Scene) -> Derived:
    num = scene.numerics
    preset = num.preset
    d_max = max((s.diameter for s in scene.species), default=None)
    dx, grid, lengths = grid_of(scene)
    g = float(np.linalg.norm(scene.gravity))
    nu = scene.fluid.kinematic_viscosity
    u_b = scene.flow.bulk_velocity if scene.flow else 0.0
    velocity_scale = _velocity_scale(scene, g)
    dt_visc = VISCOUS_LIMIT * dx**2 / nu
    dt_contact = _contact_time_step(scene, g)
    dt, dt_mode = _time_step(scene, dx, velocity_scale, dt_visc, dt_contact)
    n_steps, t_end, time_limit = _end(scene, dt)

    counts_random = dict(zip([s.name for s in scene.species], scene.random_counts(),
                             strict=True))
    placed = Counter(p.species for p in scene.particles)
    counts_placed = {s.name: placed[s.name] for s in scene.species}
    retraction = num.marker_retraction if num.marker_retraction is not None \
        else preset.marker_retraction
    markers = {s.name: (num.markers or marker_count(s.diameter / dx, retraction))
               for s in scene.species}
    n_markers = sum(markers[n] * (counts_random[n] + counts_placed[n]) for n in markers)
    n_cells = math.prod(grid)
    n_particles = sum(counts_random.values()) + sum(counts_placed.values())
    substeps = num.particle_substeps or preset.particle_substeps
    precision = num.precision or DEFAULT_PRECISION
    return Derived(
        fidelity=num.fidelity or DEFAULT_FIDELITY,
        precision=precision,
        dx=dx,
        grid=grid,
        lengths=lengths,
        domain=GridDomain(scene.domain.kind, lengths, tuple(scene.domain.walls),
                          getattr(scene.domain, "diameter", None)),
        cells_per_diameter=(d_max / dx) if d_max else None,
        dt=dt,
        dt_mode=dt_mode,
        dt_advective_limit=CFL_LIMIT * dx / velocity_scale,
        dt_viscous_limit=dt_visc,
        dt_contact_limit=dt_contact,
        velocity_scale=velocity_scale,
        cfl=velocity_scale * dt / dx,
        viscous_number=nu * dt / dx**2,
        reynolds_bulk=abs(u_b) * scene.reference_length / nu if scene.flow else None,
        shields=_shields(scene, g),
        counts_random=counts_random,
        counts_placed=counts_placed,
        particle_substeps=substeps,
        forcing_iterations=num.forcing_iterations or preset.forcing_iterations,
        marker_retraction=retraction,
        markers=markers,
        n_steps=n_steps,
        t_end=t_end,
        step_limit=scene.run.steps,
        time_limit=time_limit,
        memory_bytes=(n_cells * ARRAYS_PER_CELL * np.dtype(precision).itemsize
                      + n_markers * BYTES_PER_MARKER + n_particles * BYTES_PER_PARTICLE),
        estimated_wall_s=n_steps * 1e-9 * (
            n_cells * NS_PER_CELL_STEP * CELL_COST[precision] + n_markers * NS_PER_MARKER_STEP
            + (3 * substeps * n_particles * NS_PER_PARTICLE_SUBSTEP if n_particles > 0 else 0)),
        output_bytes=_output_bytes(scene.run, t_end, n_cells, n_particles),
        models=_models(scene, n_particles),
    )


FRAME_FLOATS_PER_PARTICLE = 3 * len(PARTICLE_ARRAYS)
"""Position, velocity, angular velocity and hydrodynamic force of a particle in each frame."""
FIELD_FLOATS_PER_CELL = 4
"""u, v, w, p in each field snapshot and checkpoint."""
CHECKPOINT_SLOTS = 2
DEFAULT_FRAMES = 200
"""Frames of a run whose scene gives no ``run.output_interval``."""


def frame_interval(run: Run, t_end: float) -> float:
    """Simulated seconds between frames: ``run.output_interval``, else t_end / DEFAULT_FRAMES
    (the frame writers' schedule, engine/writers.py)."""
    return run.output_interval or t_end / DEFAULT_FRAMES


def _output_bytes(run: Run, t_end: float, n_cells: int, n_particles: int) -> int:
    """The store's size bound: frames every ``frame_interval``, field snapshots on
    run.field_interval, two checkpoint slots (float64, before compression)."""
    n_frames = math.floor(t_end / frame_interval(run, t_end)) + 2
    n_fields = math.floor(t_end / run.field_interval) + 2 if run.field_interval else 0
    return 8 * (n_frames * (n_particles * FRAME_FLOATS_PER_PARTICLE + 16)
                + (n_fields + CHECKPOINT_SLOTS) * n_cells * FIELD_FLOATS_PER_CELL
                + CHECKPOINT_SLOTS * n_particles * FRAME_FLOATS_PER_PARTICLE)


