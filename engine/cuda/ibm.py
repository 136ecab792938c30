"""``CudaParticleModel``: the rigid spheres and their IBM coupling on one NVIDIA GPU, the device
twin of ``engine.ibm.model.ParticleModel`` (method.md sections 5 and 7)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numba import cuda
from numpy.typing import NDArray

from pipebed.engine.contacts.state import ContactSetup, ContactState
from pipebed.engine.cuda import ibm_kernels as kern
from pipebed.engine.cuda.contacts import advance
from pipebed.engine.cuda.rigid import (
    PACK_DV,
    PACK_DW,
    PACK_FIXED,
    PACK_FORCE,
    PACK_OMEGA,
    PACK_POSITION,
    PACK_TORQUE,
    PACK_VELOCITY,
    PACK_WIDTH,
    Array,
    coupling,
    free_motion,
)
from pipebed.engine.grid import Grid
from pipebed.engine.ibm.model import ParticleModel
from pipebed.engine.markers import DEFAULT_RETRACTION
from pipebed.engine.model import StageModel


class CudaParticleModel(StageModel):
    """Rigid spheres coupled to the fluid by Uhlmann's IBM, one call per RK stage, on the GPU.

    The same model, arguments and arithmetic as ``ParticleModel`` (whose docstring states the
    coupling (3), (4) with (30)-(33), the forcing (8), (13), (14) and the slip relaxation); the
    marker layout (counts, unit points, volumes, pipe-wall masks) is built by a ``ParticleModel``
    on the host and copied to the device once. ``begin_stage`` and ``stage`` take the velocity
    components as numba device arrays with the CPU fields' ghost layout, (nx + 2, ny + 2,
    nz + 2) float64, and force them in place with the kernels of ``engine.cuda.ibm_kernels``;
    the markers, their forces and the internal-fluid integrals stay on the device.

    Where the particle state lives: ``particles`` (NumPy, on the host) stays the state that
    ``kinematics``, ``state_arrays``, ``load_state``, the writers and a failed step's restore
    see. Each ``begin_stage`` and ``stage`` copies it to the device in one (n, 22) array
    (``engine.cuda.rigid``'s ``pack``: position, velocity, angular velocity, fixed flag) and
    ``stage`` copies that array back at its end with the stage's force, torque and increments:
    two transfers of a few kB per stage for hundreds of spheres. Without contacts the rigid-body
    update (``engine.cuda.rigid.free_motion``) runs on the device before the copy back. With
    ``contacts`` the sub-steps (34)-(36) with collisions and lubrication run on the device too
    (``engine.cuda.contacts.advance``, one upload and one download a stage): on the host they
    would cost about 3 x substeps x N x 0.15 us a step on one core (``NS_PER_PARTICLE_SUBSTEP``),
    8 ms for paper case 3 at 50 sub-steps against issue 16's 9 ms for the whole step.

    ``hydrodynamic_force`` / ``hydrodynamic_torque`` (NumPy, N and N m): as on the CPU, the
    stage-weighted mean of the step. ``X`` and ``marker_force`` copy the markers' positions and
    accumulated forces to the host (for tests and diagnostics). The checkpoint (``state_arrays``)
    holds NumPy arrays under the CPU model's keys, so it resumes on either device.
    """

    name = "particles"

    def __init__(self, grid: Grid, particles: Any, *, rho_f: float, nu: float,
                 gravity: Sequence[float], n_markers: int | Sequence[int] | None = None,
                 retraction: float = DEFAULT_RETRACTION, forcing_iterations: int = 1,
                 contacts: ContactSetup | None = None,
                 solid_masks: Sequence[NDArray[np.bool_]] | None = None,
                 slip_time: float | None = None) -> None:
        host = ParticleModel(grid, particles, rho_f=rho_f, nu=nu, gravity=gravity,
                             n_markers=n_markers, retraction=retraction,
                             forcing_iterations=forcing_iterations, contacts=contacts,
                             solid_masks=solid_masks, slip_time=slip_time)
        self.grid = grid
        self.particles = particles
        self.contacts = contacts
        self.rho_f = host.rho_f
        self.nu = host.nu
        self.gravity = host.gravity
        self.retraction = host.retraction
        self.forcing_iterations = host.forcing_iterations
        self.slip_time = slip_time
        self.dx = host.dx
        self.lengths = host.lengths
        self.periodic = host.periodic
        self.n_markers = host.n_markers
        self.first = host.first
        self.owner = host.owner
        self.offset = host.offset
        self.dV = host.dV
        self.radius = host.radius
        self.volume = host.volume
        self.mass = host.mass
        self.inertia = host.inertia
        n, m = self.radius.size, int(self.first[-1])
        self._n, self._m = n, m

        dev = cuda.to_device
        self._origin = dev(np.ascontiguousarray(host.origin))
        self._periodic = dev(host.periodic)
        self._lengths = dev(np.ascontiguousarray(host.lengths, dtype=np.float64))
        self._shape = dev(host._shape)
        self._solid = dev(host._solid.astype(np.uint8))
        self._near = dev(host._near.astype(np.uint8))
        self._use_solid = int(host._use_solid)
        self._owner = dev(host.owner)
        self._first = dev(host.first)
        self._offset = dev(np.ascontiguousarray(host.offset))
        self._dV = dev(host.dV)
        self._radius = dev(self.radius)
        self._mass = dev(self.mass)
        self._volume = dev(self.volume)
        self._inertia = dev(self.inertia)
        self._gravity = dev(self.gravity)
        self._X = cuda.device_array((m, 3))
        self._U = cuda.device_array((m, 3))
        self._U_from = dev(np.zeros((m, 3)))
        self._F = cuda.device_array((m, 3))
        self._marker_force = dev(np.zeros((m, 3)))
        self._kept = cuda.device_array((m, 3))
        self._kept_moment = cuda.device_array((m, 3, 3))
        self._ibm_force = cuda.device_array((n, 3))
        self._ibm_torque = cuda.device_array((n, 3))
        self._momentum = dev(np.zeros((n, 3)))
        self._angular = dev(np.zeros((n, 3)))
        self._momentum_prev = dev(np.zeros((n, 3)))
        self._angular_prev = dev(np.zeros((n, 3)))
        n_planes = kern.plane_count(float(self.radius.max()) if n else 0.0, self.dx)
        self._partial = cuda.device_array((n, 3, n_planes, 4))
        self._host_pack = np.zeros((n, PACK_WIDTH))
        self._pack = dev(self._host_pack)
        self._has_history = False
        self._sum_force = np.zeros((n, 3))
        self._sum_torque = np.zeros((n, 3))
        self._sum_time = 0.0
        self.hydrodynamic_force = np.zeros((n, 3))
        self.hydrodynamic_torque = np.zeros((n, 3))

    # ---- host <-> device ---------------------------------------------------------------------
    def _upload(self) -> None:
        """The particle state (host ``particles``) into the device ``pack``: one copy."""
        p, h = self.particles, self._host_pack
        h[:, PACK_POSITION:PACK_POSITION + 3] = p.position
        h[:, PACK_VELOCITY:PACK_VELOCITY + 3] = p.velocity
        h[:, PACK_OMEGA:PACK_OMEGA + 3] = p.angular_velocity
        h[:, PACK_FIXED] = np.asarray(p.fixed, dtype=bool)
        self._pack.copy_to_device(h)

    def _download(self) -> NDArray[np.float64]:
        """The device ``pack`` (state and the stage's coupling) to the host: one copy."""
        self._pack.copy_to_host(self._host_pack)
        return self._host_pack

    # ---- the kernels ---------------------------------------------------------------------------
    def _place_markers(self) -> None:
        kern.place_markers[kern.launch(self._m)](self._pack, self._owner, self._offset, self._X)

    def _interpolate(self, u: Array, v: Array, w: Array, out: Array) -> None:
        kern.interpolate[kern.launch(3 * self._m)](u, v, w, self._X, self.dx, self._origin,
                                                   self._periodic, out)

    def _integrals(self, u: Array, v: Array, w: Array, momentum: Array, angular: Array) -> None:
        """(32), (33) at the positions in ``pack``: plane sums, then one sum per particle."""
        n_threads = self._n * 3 * self._partial.shape[2]
        kern.integrals_planes[kern.launch(n_threads)](u, v, w, self._pack, self._radius,
                                                      self.dx, self._origin, self._periodic,
                                                      self._partial)
        kern.integrals_reduce[kern.launch(self._n)](self._partial, self.dx, momentum, angular)

    # ---- StageModel --------------------------------------------------------------------------
    def begin_stage(self, u: Array, v: Array, w: Array) -> None:
        """The fluid velocity at the markers as the stage begins (u^{k-1}, before the
        predictor), from which ``stage`` relaxes the slip (``ParticleModel.begin_stage``)."""
        if self._n == 0:
            return
        self._upload()
        self._place_markers()
        self._interpolate(u, v, w, self._U_from)

    def stage(self, u: Array, v: Array, w: Array, k: int, zeta_dt: float) -> None:
        """RK stage k (0, 1, 2) of length zeta_dt = zeta_k dt on the device fields u, v, w:
        forcing (13), (14), (8) in place (with the ghost images refreshed), coupling (3), (4)
        with (30)-(33), then the particles advance over the stage (``ParticleModel.stage``)."""
        if self._n == 0:
            return
        relax = 1.0 if self.slip_time is None else zeta_dt / self.slip_time
        self._upload()
        if not self._has_history:
            self._integrals(u, v, w, self._momentum_prev, self._angular_prev)
            self._has_history = True
        m = self._m
        self._place_markers()
        kern.kept_shares[kern.launch(m)](self._X, self.dx, self._shape, self._origin,
                                         self._periodic, self._solid, self._near,
                                         self._use_solid, self._kept, self._kept_moment)
        for it in range(self.forcing_iterations):
            self._interpolate(u, v, w, self._U)
            kern.marker_forces[kern.launch(m)](self._U, self._U_from, relax, self._offset,
                                               self._owner, self._pack, 1.0 / zeta_dt, self._F,
                                               self._marker_force, int(it == 0))
            kern.spread[kern.launch(3 * m)](u, v, w, self._X, self._F, self._dV, zeta_dt,
                                            self.dx, self._origin, self._periodic)
            kern.refresh_ghosts[kern.launch(3 * m)](u, v, w, self._X, self.dx, self._origin,
                                                    self._periodic)
        kern.marker_moments[kern.launch(self._n)](self._marker_force, self._dV, self._offset,
                                                  self._first, self._kept, self._kept_moment,
                                                  self._ibm_force, self._ibm_torque)
        self._integrals(u, v, w, self._momentum, self._angular)
        coupling[kern.launch(self._n)](self._pack, self._momentum, self._angular,
                                       self._momentum_prev, self._angular_prev, self._ibm_force,
                                       self._ibm_torque, self.rho_f, zeta_dt, self._mass,
                                       self._volume, self._inertia, self._gravity)
        if self.contacts is None:
            free_motion[kern.launch(self._n)](self._pack, zeta_dt, self._lengths,
                                              self._periodic)
        pack = self._download()
        force = pack[:, PACK_FORCE:PACK_FORCE + 3]
        torque = pack[:, PACK_TORQUE:PACK_TORQUE + 3]
        if k == 0:
            self._sum_force[:] = 0.0
            self._sum_torque[:] = 0.0
            self._sum_time = 0.0
        self._sum_force += zeta_dt * force
        self._sum_torque += zeta_dt * torque
        self._sum_time += zeta_dt
        self.hydrodynamic_force = self._sum_force / self._sum_time
        self.hydrodynamic_torque = self._sum_torque / self._sum_time
        p = self.particles
        if self.contacts is None:
            p.position[:] = pack[:, PACK_POSITION:PACK_POSITION + 3]
            p.velocity[:] = pack[:, PACK_VELOCITY:PACK_VELOCITY + 3]
            p.angular_velocity[:] = pack[:, PACK_OMEGA:PACK_OMEGA + 3]
            return
        c = self.contacts
        advance(p, c.state, c.geometry, c.params, pack[:, PACK_DV:PACK_DV + 3].copy(),
                pack[:, PACK_DW:PACK_DW + 3].copy(), zeta_dt, c.n_sub)

    @property
    def X(self) -> NDArray[np.float64]:
        """The marker positions of the last stage, copied to the host."""
        return self._X.copy_to_host()

    @property
    def marker_force(self) -> NDArray[np.float64]:
        """The markers' forces of the last stage, summed over the forcing iterations (host)."""
        return self._marker_force.copy_to_host()

    def kinematics(self) -> dict[str, NDArray[np.float64]]:
        p = self.particles
        return {"position": p.position, "velocity": p.velocity,
                "angular_velocity": p.angular_velocity}

    def state_arrays(self) -> dict[str, NDArray[np.float64]]:
        """For a checkpoint, as ``ParticleModel.state_arrays`` (NumPy arrays, the same keys):
        the particles, the internal-fluid integrals of the last stage (copied from the device)
        and the contact history."""
        state = {**{k: v.copy() for k, v in self.kinematics().items()},
                 "ibm_momentum_prev": self._momentum_prev.copy_to_host(),
                 "ibm_angular_prev": self._angular_prev.copy_to_host(),
                 "ibm_has_history": np.array([float(self._has_history)])}
        if self.contacts is not None:
            state.update({f"contact_{k}": v for k, v in self.contacts.state.to_arrays().items()})
        return state

    def load_state(self, d: Mapping[str, Any]) -> None:
        """Restore what ``state_arrays`` saved (on this device or the CPU)."""
        for name, array in self.kinematics().items():
            array[...] = d[name]
        self._momentum_prev.copy_to_device(np.ascontiguousarray(d["ibm_momentum_prev"],
                                                                dtype=np.float64))
        self._angular_prev.copy_to_device(np.ascontiguousarray(d["ibm_angular_prev"],
                                                               dtype=np.float64))
        self._has_history = bool(np.asarray(d["ibm_has_history"]).ravel()[0])
        if self.contacts is not None:
            self.contacts.state = ContactState.from_arrays(
                {k.removeprefix("contact_"): v for k, v in d.items() if k.startswith("contact_")})
