"""The simulation: assembles only the models a scene needs; the time step reads on one screen.

One step (method.md section 3), for each RK3 stage k with zeta_k dt:
    u*   predictor (5)-(6)                               fluid.predictor
    u**  pipe-wall forcing (7), (12)                     walls.PipeWall.stage
    u*** particle forcing (8) and particle motion        ibm.ParticleModel.stage
    u^k  projection (9)-(11)                             pressure.PoissonSolver.project
         flow-rate control                               flowrate.FlowRateControl.stage

The wall, the particles and the flow-rate control are models (``engine.model.StageModel``): each
does its stage work, keeps its checkpoint state and its timer; ``forcings`` and ``corrections``
list the ones the scene needs, in the order of the stage.
"""

from __future__ import annotations

import math
from time import perf_counter
from typing import Any

import numpy as np

from . import rk3
from .boundary import fill_velocity_ghosts
from .contacts import ContactSetup, ContactState
from .flowrate import FlowRateControl
from .fluid import RowExtent, copy_field, kinetic_energy, max_speed, predictor
from .grid import Grid
from .ibm import ParticleModel, pipe_solid_masks
from .model import StageModel
from .placement import random_positions, settle
from .pressure import PoissonSolver
from .rigid import ContactParams, Particles
from .scene import CFL_LIMIT, Scene
from .walls import PipeWall


class SimulationError(RuntimeError):
    """The run cannot go on (non-finite or runaway values); the state before is kept."""


class Simulation:
    """A scene on its grid, with its fields, particles and the models it needs.

    ``Simulation(scene)`` of a scene with ``numerics.device = "cuda"`` is an
    ``engine.cuda.simulation.DeviceSimulation``: the same step on the device."""

    def __new__(cls, scene: Scene) -> Simulation:
        if cls is Simulation and scene.numerics.device == "cuda":
            from .cuda.simulation import DeviceSimulation

            return super().__new__(DeviceSimulation)
        return super().__new__(cls)

    def __init__(self, scene: Scene) -> None:
        self.scene = scene
        self.derived = d = scene.derived()
        self.domain = d.domain
        self.grid = grid = Grid(d.grid, d.dx, d.domain.walls, d.precision)
        self.walled = np.array([not p for p in grid.periodic], dtype=np.int64)
        self.u, self.v, self.w, self.p = (grid.zeros() for _ in range(4))
        self._star = [grid.zeros() for _ in range(3)]
        self._rhs = [grid.zeros() for _ in range(3)]
        self.pressure = PoissonSolver(grid)
        self.wall = PipeWall(grid, d.domain) if d.domain.kind == "pipe" else None
        self._rows = self.wall.rows if self.wall is not None else RowExtent.whole(grid.shape)
        self.flow = self._flow_control() if scene.flow is not None else None
        self.models = list(d.models)
        self.particles: Particles | None = None
        self.particle_model: ParticleModel | None = None
        self.contacts: ContactSetup | None = None
        if d.n_particles:
            self._build_particles()
        self.forcings: list[StageModel] = [m for m in (self.wall, self.particle_model) if m]
        self.corrections: list[StageModel] = [self.flow] if self.flow is not None else []
        self.t = 0.0
        self.step_count = 0
        self.dt = d.dt
        self._speed_ref: float | None = None
        self.timers: dict[str, float] = {}
        self._previous: dict[str, np.ndarray] | None = None
        self._previous_clock = (0.0, 0)
        self._speed: float | None = None
        """max(|u|+|v|+|w|) of the fields as the last guard saw them (None: not known)."""
        self._initial_flow()

    # ---- set-up ------------------------------------------------------------------------
    def _flow_control(self) -> FlowRateControl:
        scene, grid = self.scene, self.grid
        if self.wall is not None:
            pts = self.wall.points[0]
            area = math.pi * self.wall.radius**2
            fj, fk = pts.fluid_j, pts.fluid_k
        else:
            jj, kk = np.meshgrid(np.arange(1, grid.shape[1] + 1), np.arange(1, grid.shape[2] + 1),
                                 indexing="ij")
            fj, fk = jj.ravel(), kk.ravel()
            area = grid.lengths[1] * grid.lengths[2]
        return FlowRateControl(fj.astype(np.int64), fk.astype(np.int64), grid.dx, area,
                               scene.flow.bulk_velocity, self.walled)

    def _build_particles(self) -> None:
        """Particles placed at random (seeded) and by hand, their contacts and their IBM."""
        scene, d, grid = self.scene, self.derived, self.grid
        geometry = d.domain.particle_geometry()
        names = [s.name for s in scene.species]
        position, species = random_positions(
            geometry, [s.diameter for s in scene.species],
            [d.counts_random[n] for n in names], scene.run.seed)
        placed = scene.particles
        position = np.concatenate([position, np.array([p.position for p in placed]).reshape(-1, 3)])
        species = np.concatenate([species, np.array([names.index(p.species) for p in placed],
                                                    dtype=np.int32)])
        velocity = np.zeros_like(position)
        omega = np.zeros_like(position)
        fixed = np.zeros(len(species), dtype=bool)
        n_random = len(species) - len(placed)
        for i, p in enumerate(placed):
            velocity[n_random + i] = p.velocity
            omega[n_random + i] = p.angular_velocity
            fixed[n_random + i] = p.fixed
        diameter = np.array([s.diameter for s in scene.species])[species]
        density = np.array([s.density for s in scene.species])[species]
        self.particles = Particles.create(position, diameter / 2.0, density, species, velocity,
                                          omega, fixed)
        col = scene.collisions
        if col.enabled:
            params = ContactParams(
                fluid_dt=d.dt, viscosity=scene.fluid.dynamic_viscosity, friction=col.friction,
                restitution_normal=col.restitution_normal,
                restitution_tangential=col.restitution_tangential,
                stretch_steps=col.stretch_steps, lubrication=col.lubrication,
                grid_spacing=d.dx)
            self.contacts = ContactSetup(ContactState(), geometry, params, d.particle_substeps)
            if scene.run.initial == "settled":
                settle(self.particles, geometry, params, scene.fluid.density,
                       scene.fluid.dynamic_viscosity, scene.gravity, t_max=2.0,
                       state=self.contacts.state)
                self.models.append("settled_start")
        overrides = scene.numerics.markers
        self.particle_model = self._particle_model_class()(
            grid, self.particles, rho_f=scene.fluid.density, nu=scene.fluid.kinematic_viscosity,
            gravity=scene.gravity, n_markers=overrides, retraction=d.marker_retraction,
            forcing_iterations=d.forcing_iterations, contacts=self.contacts,
            solid_masks=None if self.wall is None else pipe_solid_masks(self.wall),
            slip_time=d.dt / 3.0)

    def _particle_model_class(self) -> type[ParticleModel]:
        """The IBM model of the particles (engine.cuda's on the device)."""
        return ParticleModel

    def _initial_flow(self) -> None:
        """The developed laminar profile (the paper's shock start), or rest without a flow."""
        if self.flow is None:
            return
        grid, u_b = self.grid, self.scene.flow.bulk_velocity
        y = grid.coordinates(0, 1)[:, None]
        z = grid.coordinates(0, 2)[None, :]
        if self.wall is not None:
            cy, cz = self.wall.centre
            r2 = ((y - cy) ** 2 + (z - cz) ** 2) / self.wall.radius**2
            profile = np.maximum(2.0 * u_b * (1.0 - r2), 0.0)
        else:
            profile = np.full((y.size, z.size), u_b)
            for axis, coord in ((1, y), (2, z)):
                if not grid.periodic[axis]:
                    h = grid.lengths[axis]
                    profile = profile * 6.0 * (coord / h) * (1.0 - coord / h)
        self.u[:] = profile[None, :, :]
        fill_velocity_ghosts(self.u, self.v, self.w, self.walled)
        if self.wall is not None:
            self.wall.force(self.u, self.v, self.w)
        self.flow.correct(self.u, 1.0)
        self.flow.gx = 0.0

    # ---- time stepping -------------------------------------------------------------------
    def time_step(self) -> float:
        """dt of the next step: fixed, or adapted to the CFL number when the scene gives cfl."""
        d = self.derived
        dt = d.dt
        if self.scene.numerics.dt is None:
            cfl = self.scene.numerics.cfl or self.scene.numerics.preset.cfl
            speed = self._speed if self._speed is not None else self._max_speed()
            if self.particles is not None and len(self.particles):
                speed = max(speed, float(np.abs(self.particles.velocity).sum(axis=1).max()))
            if speed > 0.0:
                dt = min(dt, cfl * d.dx / speed)
        # The last step is shortened to land on the end time; an overshoot of rounding size
        # keeps the full step, so that a run ending on a step boundary takes the same steps as
        # a longer one (a finished run continued later is then bit for bit the longer run).
        end = d.time_limit
        return end - self.t if end is not None and self.t + dt > end * (1.0 + 1e-12) else dt

    def step(self) -> None:
        """Advance one time step of three RK3 stages (the cost of each part in ``timers``)."""
        if self._speed_ref is None:
            self._speed_ref = max(self.derived.velocity_scale, self._max_speed())
        self._keep_previous()
        dt = self.dt = self.time_step()
        for k in range(3):
            self.stage(k, dt)
        self.t += dt
        self.step_count += 1
        self._guard()

    def stage(self, k: int, dt: float) -> None:
        """RK3 stage k (0, 1, 2) of a step of length dt. Every operator that writes velocities
        leaves their ghost layers filled, so each reader (the divergence of (9) first of all)
        sees the field it acts on; the predictor's are filled here, or by the pipe wall's
        forcing (7), which reads none of them."""
        zeta_dt = rk3.ZETA[k] * dt
        gx = self.flow.gx if self.flow is not None else 0.0
        lap = self._lap
        clock = perf_counter()
        for model in self.forcings:
            model.begin_stage(self.u, self.v, self.w)
        us, vs, ws = self._star
        predictor(self.u, self.v, self.w, self.p, us, vs, ws, *self._rhs,
                  self.scene.fluid.kinematic_viscosity, self.grid.dx, dt,
                  rk3.ALPHA[k], rk3.BETA[k], rk3.ZETA[k], gx, *self._rows.bounds)
        self._star = [self.u, self.v, self.w]
        self.u, self.v, self.w = us, vs, ws
        if self.wall is None:  # else the pipe wall's forcing, next, fills them after its pass
            fill_velocity_ghosts(self.u, self.v, self.w, self.walled)
        clock = lap("advection_diffusion", clock)
        for model in self.forcings:
            model.stage(self.u, self.v, self.w, k, zeta_dt)
            clock = lap(model.name, clock)
        self.pressure.project(self.u, self.v, self.w, self.p, zeta_dt)
        clock = lap("pressure", clock)
        for model in self.corrections:
            model.stage(self.u, self.v, self.w, k, zeta_dt)
            clock = lap(model.name, clock)

    def _max_speed(self) -> float:
        """max(|u| + |v| + |w|) of the fluid (NaN if a value is not finite)."""
        return max_speed(self.u, self.v, self.w)

    def _lap(self, part: str, since: float) -> float:
        now = perf_counter()
        self.timers[part] = self.timers.get(part, 0.0) + now - since
        return now

    def _guard(self) -> None:
        speed = self._speed = self._max_speed()  # reused by the next time_step
        limit = 1e3 * self._speed_ref
        bad = None
        if not math.isfinite(speed):
            names = [n for n in ("u", "v", "w") if not np.isfinite(getattr(self, n)).all()]
            bad = f"the fluid velocity field {', '.join(names)} is not finite"
        elif speed > limit:
            names = [n for n in ("u", "v", "w")
                     if np.abs(getattr(self, n)).max() > limit / 3.0] or ["u, v, w"]
            bad = (f"the fluid velocity field {', '.join(names)} runs away (|u|+|v|+|w| = "
                   f"{speed:.3e} m/s > {limit:.3e})")
        elif self.particles is not None and len(self.particles):
            bad = self._particle_trouble(limit)
        if bad is None and speed * self.dt / self.grid.dx > 2.0 * CFL_LIMIT:
            bad = (f"the CFL number {speed * self.dt / self.grid.dx:.2f} is far beyond the "
                   f"stability limit {CFL_LIMIT:.2f}: lower numerics.dt or give numerics.cfl")
        if bad:
            message = f"step {self.step_count}, t = {self.t:.6e} s: {bad}"
            self._restore_previous()
            raise SimulationError(message)

    def _particle_trouble(self, limit: float) -> str | None:
        """What is wrong with the spheres after a step, if anything: a position that is not
        finite, a velocity above ``limit`` (|u|+|v|+|w|, m/s), a centre outside the pipe."""
        p = self.particles
        bad = ~np.isfinite(p.position).all(axis=1) | ~np.isfinite(p.velocity).all(axis=1)
        if bad.any():
            return f"the position or velocity of particle {int(np.argmax(bad))} is not finite"
        speed = np.abs(p.velocity).sum(axis=1)
        if speed.max() > limit:
            i = int(np.argmax(speed))
            return (f"the velocity of particle {i} runs away (|u|+|v|+|w| = {speed[i]:.3e} m/s "
                    f"> {limit:.3e})")
        if self.wall is not None:
            r = np.hypot(p.position[:, 1] - self.wall.centre[0],
                         p.position[:, 2] - self.wall.centre[1])
            if r.max() > self.wall.radius:
                i = int(np.argmax(r))
                return (f"particle {i} left the pipe: its centre is {r[i]:.3e} m from the axis, "
                        f"the radius is {self.wall.radius:.3e} m (lower numerics.dt)")
        return None

    def _keep_previous(self) -> None:
        """Copy the state at the start of the step, so a failing step can be undone."""
        if self._previous is None:
            self._previous = {k: np.empty_like(v) for k, v in self._kinematics().items()}
        for k, v in self._kinematics().items():
            copy_field(self._previous[k], v)
        self._previous_clock = (self.t, self.step_count)

    def _restore_previous(self) -> None:
        self._speed = None
        for k, v in self._kinematics().items():
            copy_field(v, self._previous[k])
        self.t, self.step_count = self._previous_clock

    def _kinematics(self) -> dict[str, np.ndarray]:
        out = {"u": self.u, "v": self.v, "w": self.w, "p": self.p}
        for model in self.forcings + self.corrections:
            out.update({f"{model.name}.{k}": v for k, v in model.kinematics().items()})
        return out

    def proceed(self) -> bool:
        """True while none of the scene's stopping criteria (t_end, t_star_end, steps) is met."""
        d = self.derived
        return ((d.step_limit is None or self.step_count < d.step_limit)
                and (d.time_limit is None or self.t < d.time_limit * (1.0 - 1e-12)))

    def fraction_done(self) -> float:
        """How far the run is towards the first of its stopping criteria to be met (0 to 1)."""
        d = self.derived
        parts = [self.step_count / d.step_limit] if d.step_limit is not None else []
        if d.time_limit is not None:
            parts.append(self.t / d.time_limit)
        return min(1.0, max(parts))

    def run_steps(self, n: int) -> None:
        for _ in range(n):
            self.step()

    # ---- diagnostics -------------------------------------------------------------------
    @property
    def t_star(self) -> float:
        u_b = abs(self.scene.flow.bulk_velocity) if self.scene.flow else 0.0
        return self.t * u_b / self.scene.reference_length if u_b else 0.0

    def pressure_gradient(self) -> float:
        """Mean streamwise pressure gradient dp/dx over the last step (Pa/m; negative when
        driving along +x): the zeta-weighted mean of the stages' uniform body force."""
        if self.flow is None:
            return 0.0
        gx = self.flow.gx_step if self.step_count else self.flow.gx
        return -self.scene.fluid.density * gx

    def flow_rate(self) -> float:
        return self.flow.flow_rate(self.u) if self.flow is not None else 0.0

    def kinetic_energy(self) -> float:
        """Fluid kinetic energy per unit mass averaged over the box (m^2/s^2)."""
        return kinetic_energy(self.u, self.v, self.w)

    # ---- checkpoints ---------------------------------------------------------------------
    def state_arrays(self) -> dict[str, Any]:
        """Everything needed to continue bit for bit: the fields, the clock, and each model's
        state under its name (``name.key``)."""
        state: dict[str, Any] = {
            "u": self.u, "v": self.v, "w": self.w, "p": self.p,
            "clock": np.array([self.t, self.dt]),
            "step": np.array([self.step_count]),
        }
        for model in self.forcings + self.corrections:
            state.update({f"{model.name}.{k}": v for k, v in model.state_arrays().items()})
        if isinstance(self.pressure, PoissonSolver):  # the FFTW wisdom of its plans
            state.update({f"pressure.{k}": v for k, v in self.pressure.state_arrays().items()})
        return state

    def load_state(self, state: dict[str, np.ndarray]) -> None:
        self._speed = None
        for name in ("u", "v", "w", "p"):
            getattr(self, name)[...] = state[name]
        self.t, self.dt = (float(x) for x in state["clock"][:2])
        self.step_count = int(state["step"][0])
        for model in self.forcings + self.corrections:
            prefix = f"{model.name}."
            model.load_state({k.removeprefix(prefix): v for k, v in state.items()
                              if k.startswith(prefix)})
        if isinstance(self.pressure, PoissonSolver):
            self.pressure.load_state({k.removeprefix("pressure."): v for k, v in state.items()
                                      if k.startswith("pressure.")})
