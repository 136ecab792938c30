"""``ParticleModel``: rigid spheres coupled to the fluid by the IBM kernels, one call per RK
stage (method.md sections 5 and 7)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipebed.engine.contacts.integration import advance, free_motion
from pipebed.engine.contacts.state import ContactSetup, ContactState
from pipebed.engine.grid import Grid
from pipebed.engine.ibm.integrals import internal_integrals, kept_shares, marker_moments
from pipebed.engine.ibm.kernels import (
    Spheres,
    counting_sort,
    interpolate,
    interpolate_pair,
    marker_forces,
    marker_slabs,
    near_boundary,
    place_markers,
    refresh_near_ghosts,
    slab_layout,
    spread,
)
from pipebed.engine.markers import (
    DEFAULT_RETRACTION,
    marker_count,
    marker_volume,
    retracted_radius,
    saff_kuijlaars,
)
from pipebed.engine.model import StageModel


def _counts(radius: NDArray[np.float64], species: NDArray[np.int32], dx: float,
            n_markers: int | Sequence[int] | Mapping[int, int] | None,
            retraction: float) -> NDArray[np.int64]:
    """Markers per particle: the override (one count, or one per species index) or the rule."""
    if n_markers is None:
        return np.array([marker_count(2.0 * r / dx, retraction) for r in radius], dtype=np.int64)
    if isinstance(n_markers, int | np.integer):
        return np.full(radius.size, int(n_markers), dtype=np.int64)
    return np.array([int(n_markers[int(s)]) for s in species], dtype=np.int64)


def pipe_solid_masks(wall: Any) -> list[NDArray[np.bool_]]:
    """The ``solid_masks`` of ``ParticleModel`` for an ``engine.walls.PipeWall``: per component,
    the padded (ny + 2, nz + 2) cross-section, True on the points inside the wall (r >= R), whose
    velocity the wall forcing resets."""
    shape = (wall.grid.shape[1] + 2, wall.grid.shape[2] + 2)
    masks = []
    for pts in wall.points:
        solid = np.zeros(shape, dtype=np.bool_)
        solid[pts.solid_j, pts.solid_k] = True
        masks.append(solid)
    return masks


def _solid_layout(grid: Grid, solid_masks: Sequence[NDArray[np.bool_]] | None
                  ) -> tuple[NDArray[np.bool_], NDArray[np.bool_], int]:  # fmt: skip
    """The ``solid``, ``near`` and ``use_solid`` arguments of ``kept_shares``: the three padded
    (ny + 2, nz + 2) masks stacked, and True where a solid point of any component lies within two
    indices in j and k (wrapped); placeholders and 0 without masks."""
    if solid_masks is None:
        return np.zeros((3, 1, 1), dtype=np.bool_), np.zeros((1, 1), dtype=np.bool_), 0
    cross = (grid.shape[1] + 2, grid.shape[2] + 2)
    masks = [np.asarray(s, dtype=np.bool_) for s in solid_masks]
    if len(masks) != 3 or any(s.shape != cross for s in masks):
        raise ValueError(f"solid_masks: three bool arrays of shape {cross} expected")
    solid = np.ascontiguousarray(np.stack(masks))
    inner = solid[:, 1:-1, 1:-1].any(axis=0)
    near = np.zeros(cross, dtype=np.bool_)
    for dj in range(-2, 3):
        for dk in range(-2, 3):
            near[1:-1, 1:-1] |= np.roll(inner, (dj, dk), axis=(0, 1))
    return solid, near, 1


class ParticleModel(StageModel):
    """Rigid spheres coupled to the fluid by Uhlmann's IBM, one call per RK stage.

    ``stage`` takes u** (after the pipe-wall forcing), adds zeta_k dt f in place (u***, eq. (8)) and
    advances the particles over the stage with the coupling of (3), (4) in the Breugem (2012) /
    Kempe & Frohlich (2012) form, integrated over the stage of length zeta_k dt:

        m_p du_c   = -rho_f zeta_k dt sum_l F_l dV_l + rho_f [I_k - I_{k-1}]
                     + (rho_p - rho_f) V_p g zeta_k dt + (contacts)
        I_p dw_c   = -rho_f zeta_k dt sum_l r_l x F_l dV_l + rho_f [L_k - L_{k-1}] + (contacts)

    with I, L the fluid momentum and angular momentum inside the sphere, (32), (33).

    Where the internal integrals are evaluated: I_k = I(u***_k, x_c^{k-1}), the field *after*
    the particle forcing of this stage, on the sphere where it sits during this stage (before it
    moves); I_{k-1} is the same quantity stored from the previous stage (field u***_{k-1}, the
    position of that stage). Each integral pairs a field and a position of the same instant, the
    differences telescope over the run (the total impulse is exact), they include the pressure
    impulse of the previous projection and the viscous and advective change of this stage, and
    the forcing that lands inside the sphere appears on both sides, so the particle feels only
    the part of its forcing that leaves its volume. Measured (tests/test_particles_flow.py, one
    sphere in a closed box, 8 cells per diameter): stable and free of growing oscillations for
    density ratios 0.5 to 100 (0.5 checked over 500 steps to its terminal velocity); 0.4 grows
    slowly and blows up after ~85 steps, 0.3 at 12 cells per diameter oscillates. The rigid-body
    approximation I = V_p u_c (Uhlmann 2005) would fail below about 1.2. On the very first stage
    (no history) I_{k-1} is taken from u** at the same position. The sphere's inertia in an
    acceleration is that of a sphere about 0.5 dx larger, whose kernel shell the forcing moves
    with it: added-mass coefficient 1.18, 0.92, 0.80 at 8, 12, 16 cells per diameter against
    1/2 (tests/test_ibm.py, docs/validation_particles.md); it converges at first order in dx.

    Gravity: the fluid carries no hydrostatic pressure; each particle feels its net weight
    (rho_p - rho_f) V_p g, so a sphere of density ratio 1 feels no net force and a bed at rest
    stays at rest.

    ``hydrodynamic_force`` / ``hydrodynamic_torque`` (N, N m): the fluid's force on each particle
    (IBM integral and internal-fluid term, no weight, no contact), averaged over the stages of the
    current step with their weights zeta_k (the step value once the last stage ran). ``fixed``
    particles keep their (zero) velocity, forcing the fluid to rest at their markers, and their
    force is still measured.

    The IBM reaction sum_l F_l dV_l of (30), (31) counts, per marker and component, only the
    share of the kernel weight that lands on fluid points which keep it (``kept_shares``): not
    the ghost layers or wall faces of a box wall, and, with ``solid_masks`` (three padded
    (ny + 2, nz + 2) bool cross-sections, True inside a pipe wall: ``pipe_solid_masks``), not the
    points inside the pipe wall, whose forcing the next wall forcing erases. So the particle's
    reaction equals the momentum (and angular momentum) the fluid receives; counting the whole
    F_l dV_l gave a spurious drag near walls that grew as dt shrank (docs/validation_bounce.md).

    ``stage`` keeps the ghost layers of u, v, w valid (``refresh_near_ghosts``; the divergence of
    (9) reads them). ``contacts`` (a ``ContactSetup``) hands the stage to
    ``engine.contacts.advance``.

    ``slip_time`` tau (None: Uhlmann's target U_d in every stage): one forcing iteration leaves
    at the markers a slip proportional to the stage length, and the next stage, forcing to U_d,
    removes it whatever its own length, so after a change of dt (a short last step) the force
    and the flow-rate control's pressure gradient jump (20x and 30x for one step of dt / 100
    after a steady Stokes array). With tau, each stage relaxes the slip it inherits at the rate
    1 / tau, U_t = U_from + (zeta_k dt / tau) (U_d - U_from), U_from the fluid velocity at the
    markers as the stage began, and removes its own change of the fluid velocity in full: the
    slip and the force no longer depend on the step length (Simulation: tau = dt_max / 3, the
    mean stage of the longest step, so the mean relaxation per stage is Uhlmann's).
    """

    name = "particles"

    def __init__(self, grid: Grid, particles: Any, *, rho_f: float, nu: float,
                 gravity: Sequence[float], n_markers: int | Sequence[int] | None = None,
                 retraction: float = DEFAULT_RETRACTION, forcing_iterations: int = 1,
                 contacts: ContactSetup | None = None,
                 solid_masks: Sequence[NDArray[np.bool_]] | None = None,
                 slip_time: float | None = None) -> None:
        self.grid = grid
        self.particles = particles
        self.rho_f = float(rho_f)
        self.nu = float(nu)
        self.gravity = np.asarray(gravity, dtype=np.float64)
        self.retraction = float(retraction)
        self.forcing_iterations = int(forcing_iterations)
        self.slip_time = slip_time
        self.contacts = contacts
        dx = grid.dx
        self.dx = dx
        self.origin = np.array([grid.offsets(c) for c in range(3)])
        self.periodic = np.array(grid.periodic, dtype=np.int8)
        self.lengths = np.array(grid.lengths)

        radius = np.asarray(particles.radius, dtype=np.float64)
        n = radius.size
        counts = _counts(radius, np.asarray(particles.species), dx, n_markers, retraction)
        self.n_markers = counts
        self.first = np.concatenate(([0], np.cumsum(counts))).astype(np.int64)
        self.owner = np.repeat(np.arange(n, dtype=np.int64), counts)
        units = {c: saff_kuijlaars(int(c)) for c in np.unique(counts)}
        self.offset = np.concatenate(
            [retracted_radius(r, dx, retraction) * units[c] for r, c in zip(radius, counts,
                                                                               strict=True)])
        self.dV = np.concatenate(
            [np.full(c, marker_volume(r, dx, int(c), retraction)) for r, c in zip(radius, counts,
                                                                                 strict=True)])
        m = int(self.first[-1])
        self.X = np.empty((m, 3))
        self._U = np.empty((m, 3))
        self._U_from = np.zeros((m, 3))
        self._begin_fields: tuple[NDArray[np.float64], ...] | None = None
        self._F = np.empty((m, 3))
        self.marker_force = np.zeros((m, 3))
        self._kept = np.ones((m, 3))
        self._kept_moment = np.zeros((m, 3, 3))
        self._shape = np.array(grid.shape, dtype=np.int64)
        self._solid, self._near, self._use_solid = _solid_layout(grid, solid_masks)
        self._axis, n_slabs = slab_layout(grid.shape, grid.periodic)
        self._order = np.empty(m, dtype=np.int64)
        self._slab_start = np.empty(n_slabs + 1, dtype=np.int64)
        self._slab = np.empty(m, dtype=np.int32)
        self._near_boundary = np.empty(m, dtype=np.bool_)
        self._placed_at = np.full((radius.size, 3), np.nan)

        self.radius = radius
        self._spheres = Spheres(self.first, self.owner, self._placed_at, radius)
        self.volume = 4.0 / 3.0 * math.pi * radius**3
        self.mass = np.asarray(particles.density, dtype=np.float64) * self.volume
        self.inertia = 0.4 * self.mass * radius**2
        self._momentum = np.zeros((n, 3))
        self._angular = np.zeros((n, 3))
        self._momentum_prev = np.zeros((n, 3))
        self._angular_prev = np.zeros((n, 3))
        self._has_history = False
        self._ibm_force = np.zeros((n, 3))
        self._ibm_torque = np.zeros((n, 3))
        self._sum_force = np.zeros((n, 3))
        self._sum_torque = np.zeros((n, 3))
        self._sum_time = 0.0
        self.hydrodynamic_force = np.zeros((n, 3))
        self.hydrodynamic_torque = np.zeros((n, 3))

    def _integrals(self, u: NDArray[np.float64], v: NDArray[np.float64],
                   w: NDArray[np.float64], momentum: NDArray[np.float64],
                   angular: NDArray[np.float64]) -> None:
        p = self.particles
        internal_integrals(u, v, w, np.ascontiguousarray(p.position, dtype=np.float64),
                           self.radius, self.dx, self.origin, self.periodic, momentum, angular)

    def _place(self, position: NDArray[np.float64]) -> None:
        """The markers X at these particle positions (kept when the particles have not moved
        since the last placement: ``stage`` follows ``begin_stage`` at the same positions)."""
        if self._placed(position):
            return
        place_markers(position, self.owner, self.offset, self.X)
        self._placed_at[:] = position

    def _placed(self, position: NDArray[np.float64]) -> bool:
        """Whether the markers X sit at these particle positions."""
        return bool(np.array_equal(position, self._placed_at))

    def begin_stage(self, u: NDArray[np.float64], v: NDArray[np.float64],
                    w: NDArray[np.float64]) -> None:
        """With a ``slip_time``: the fluid velocity at the markers as the stage begins (u^{k-1},
        before the predictor), from which ``stage`` relaxes the slip. The markers are placed
        here and the fields kept; ``stage`` interpolates them, before its forcing, only when its
        relaxation reads them (relax != 1: with tau = dt / 3 the last stage of a full step has
        relax = 1 and skips it), together with its own fields when the particles have not moved
        in between (``interpolate_pair``: one evaluation of the stencils for both). So the
        fields handed here must stay unchanged until ``stage``
        (``Simulation.stage`` hands the previous stage's fields, which its predictor leaves
        alone: it writes u** into the other buffers)."""
        self._place(np.ascontiguousarray(self.particles.position, dtype=np.float64))
        self._begin_fields = (u, v, w)

    def stage(self, u: NDArray[np.float64], v: NDArray[np.float64], w: NDArray[np.float64],
              k: int, zeta_dt: float) -> None:
        """RK stage k (0, 1, 2) of length zeta_dt = zeta_k dt: forcing (13), (14), (8) in place,
        coupling (3), (4) with (30)-(33), then the particles advance over the stage. With a
        ``slip_time`` tau (``begin_stage`` called first) the marker target is
        U_from + (zeta_k dt / tau) (U_d - U_from)."""
        relax = 1.0 if self.slip_time is None else zeta_dt / self.slip_time
        # the fields of begin_stage, still to interpolate at the markers begin_stage placed
        pending = self._begin_fields if relax != 1.0 else None
        self._begin_fields = None
        p = self.particles
        fixed = np.asarray(p.fixed, dtype=bool)
        position = np.ascontiguousarray(p.position, dtype=np.float64)
        if pending is not None and not self._placed(position):
            interpolate(*pending, self.X, self.dx, self.origin, self.periodic, self._U_from,
                        self._spheres)
            pending = None
        velocity = np.where(fixed[:, None], 0.0, p.velocity)
        omega = np.where(fixed[:, None], 0.0, p.angular_velocity)
        if not self._has_history:
            self._integrals(u, v, w, self._momentum_prev, self._angular_prev)
            self._has_history = True

        self._place(position)
        marker_slabs(self.X, self._axis, self.dx, self.grid.shape[self._axis],
                     int(self.periodic[self._axis]), self._slab_start.size - 1, self._slab)
        counting_sort(self._slab, self._order, self._slab_start)
        near_boundary(self.X, self.dx, self.origin, self._shape, self._near_boundary)
        kept_shares(self.X, self.dx, self._shape, self.origin, self.periodic, self._solid,
                    self._near, self._use_solid, self._kept, self._kept_moment)
        self.marker_force[:] = 0.0
        for _ in range(self.forcing_iterations):
            if pending is not None:  # both at the same markers, their stencils evaluated once
                interpolate_pair(*pending, u, v, w, self.X, self.dx, self.origin, self.periodic,
                                 self._U_from, self._U, self._spheres)
                pending = None
            else:
                interpolate(u, v, w, self.X, self.dx, self.origin, self.periodic, self._U,
                            self._spheres)
            marker_forces(self._U, self._U_from, relax, self.offset, self.owner, velocity, omega,
                          1.0 / zeta_dt, self._F, self.marker_force)
            spread(u, v, w, self.X, self._F, self.dV, zeta_dt, self.dx, self.origin,
                   self.periodic, self._order, self._slab_start)
            refresh_near_ghosts(u, v, w, self.X, self._near_boundary, self.dx, self.origin,
                                self.periodic)
        marker_moments(self.marker_force, self.dV, self.offset, self.first, self._kept,
                       self._kept_moment, self._ibm_force, self._ibm_torque)
        self._integrals(u, v, w, self._momentum, self._angular)

        force = self.rho_f * ((self._momentum - self._momentum_prev) / zeta_dt - self._ibm_force)
        torque = self.rho_f * ((self._angular - self._angular_prev) / zeta_dt - self._ibm_torque)
        self._momentum_prev[:] = self._momentum
        self._angular_prev[:] = self._angular
        if k == 0:
            self._sum_force[:] = 0.0
            self._sum_torque[:] = 0.0
            self._sum_time = 0.0
        self._sum_force += zeta_dt * force
        self._sum_torque += zeta_dt * torque
        self._sum_time += zeta_dt
        self.hydrodynamic_force = self._sum_force / self._sum_time
        self.hydrodynamic_torque = self._sum_torque / self._sum_time

        weight = (self.mass - self.rho_f * self.volume)[:, None] * self.gravity[None, :]
        dv = zeta_dt * (force + weight) / self.mass[:, None]
        dw = zeta_dt * torque / self.inertia[:, None]
        dv[fixed] = 0.0
        dw[fixed] = 0.0
        self._advance(dv, dw, zeta_dt)

    def _advance(self, dv: NDArray[np.float64], dw: NDArray[np.float64], zeta_dt: float) -> None:
        """Particles over the stage: with contacts, the sub-stepped (34)-(36) of
        ``engine.contacts.advance``; without, their closed form with the fluid increments only
        (``engine.contacts.free_motion``)."""
        p = self.particles
        if self.contacts is not None:
            c = self.contacts
            advance(p, c.state, c.geometry, c.params, dv, dw, zeta_dt, c.n_sub)
            return
        free_motion(p, dv, dw, zeta_dt, self.lengths, self.periodic.astype(np.bool_))

    def kinematics(self) -> dict[str, NDArray[np.float64]]:
        p = self.particles
        return {"position": p.position, "velocity": p.velocity,
                "angular_velocity": p.angular_velocity}

    def state_arrays(self) -> dict[str, NDArray[np.float64]]:
        """For a checkpoint: the particles, the internal-fluid integrals of the last stage and
        the contact history (``contact_*``)."""
        state = {**self.kinematics(),
                 "ibm_momentum_prev": self._momentum_prev.copy(),
                 "ibm_angular_prev": self._angular_prev.copy(),
                 "ibm_has_history": np.array([float(self._has_history)])}
        if self.contacts is not None:
            state.update({f"contact_{k}": v for k, v in self.contacts.state.to_arrays().items()})
        return state

    def load_state(self, d: Mapping[str, Any]) -> None:
        """Restore what ``state_arrays`` saved."""
        for name, array in self.kinematics().items():
            array[...] = d[name]
        self._momentum_prev[:] = np.asarray(d["ibm_momentum_prev"])
        self._angular_prev[:] = np.asarray(d["ibm_angular_prev"])
        self._has_history = bool(np.asarray(d["ibm_has_history"]).ravel()[0])
        if self.contacts is not None:
            self.contacts.state = ContactState.from_arrays(
                {k.removeprefix("contact_"): v for k, v in d.items() if k.startswith("contact_")})
