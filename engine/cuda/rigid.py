"""The rigid-sphere update of one RK stage on the device (method.md sections 2, 5 and 7).

The particle state lives on the device in one ``pack`` array of shape (n, PACK_WIDTH), so that the
host gets it, or gives it, in one small transfer: position, velocity, angular velocity, the fixed
flag (1.0 or 0.0), then what ``coupling`` computes for the stage: the fluid's force and torque on
each sphere and the increments of velocity and angular velocity over the stage.
``free_motion`` is the closed-form update without contacts (``engine.contacts.free_motion``);
with contacts the host runs the sub-steps (34)-(36) of ``engine.contacts.advance`` on the state
it fetched (``engine.cuda.ibm.CudaParticleModel``).
"""

from __future__ import annotations

import math
from typing import Any

from numba import cuda

Array = Any
"""A numba device array (under the CUDA simulator, its NumPy-backed stand-in)."""

PACK_POSITION = 0
PACK_VELOCITY = 3
PACK_OMEGA = 6
PACK_FIXED = 9
PACK_FORCE = 10
PACK_TORQUE = 13
PACK_DV = 16
PACK_DW = 19
PACK_WIDTH = 22
"""Columns of ``pack``: the state (0:10) and the stage's coupling (10:22)."""


@cuda.jit
def coupling(pack: Array, momentum: Array, angular: Array, momentum_prev: Array,
             angular_prev: Array, ibm_force: Array, ibm_torque: Array, rho_f: float, zeta_dt: float,
             mass: Array, volume: Array, inertia: Array, gravity: Array) -> None:
    """The fluid terms of (3), (4) over the stage of length zeta_k dt (``engine.ibm.model.
    ParticleModel.stage``), I, L the internal integrals (32), (33) and the IBM sums (30), (31):

        F_h = rho_f ((I_k - I_{k-1}) / (zeta_k dt) - INT f dV)
        T_h = rho_f ((L_k - L_{k-1}) / (zeta_k dt) - INT (x - x_c) x f dV)
        du = zeta_k dt (F_h + (m_p - rho_f V_p) g) / m_p,   dw = zeta_k dt T_h / I_p

    (du = dw = 0 for a fixed sphere) into ``pack``; then I_{k-1} <- I_k, L_{k-1} <- L_k.
    One index per
    particle (grid-stride)."""
    for p in range(cuda.grid(1), pack.shape[0], cuda.gridsize(1)):
        still = pack[p, PACK_FIXED] != 0.0
        for a in range(3):
            force = rho_f * ((momentum[p, a] - momentum_prev[p, a]) / zeta_dt - ibm_force[p, a])
            torque = rho_f * ((angular[p, a] - angular_prev[p, a]) / zeta_dt - ibm_torque[p, a])
            momentum_prev[p, a] = momentum[p, a]
            angular_prev[p, a] = angular[p, a]
            weight = (mass[p] - rho_f * volume[p]) * gravity[a]
            pack[p, PACK_FORCE + a] = force
            pack[p, PACK_TORQUE + a] = torque
            pack[p, PACK_DV + a] = 0.0 if still else zeta_dt * (force + weight) / mass[p]
            pack[p, PACK_DW + a] = 0.0 if still else zeta_dt * torque / inertia[p]


@cuda.jit(device=True)
def _mod(x: float, length: float) -> float:
    """x mod length with NumPy's rounding (``np.mod``: fmod, then shifted into [0, length))."""
    m = math.fmod(x, length)
    if m != 0.0:
        if (length < 0.0) != (m < 0.0):
            m += length
    else:
        m = 0.0
    return m


@cuda.jit
def free_motion(pack: Array, zeta_dt: float, lengths: Array, periodic: Array) -> None:
    """The particle update without contacts (``engine.contacts.free_motion``): the trapezoidal
    rule (34), (35) with the stage increments du, dw of ``coupling`` spread evenly over the
    stage, in closed form

        x += zeta_k dt (u + du / 2),   u += du,   w += dw

    (free particles only), positions wrapped along the periodic axes. One index per
    particle (grid-stride)."""
    for p in range(cuda.grid(1), pack.shape[0], cuda.gridsize(1)):
        if pack[p, PACK_FIXED] == 0.0:
            for a in range(3):
                dv = pack[p, PACK_DV + a]
                pack[p, PACK_POSITION + a] += zeta_dt * (pack[p, PACK_VELOCITY + a] + 0.5 * dv)
                pack[p, PACK_VELOCITY + a] += dv
                pack[p, PACK_OMEGA + a] += pack[p, PACK_DW + a]
        for a in range(3):
            if periodic[a]:
                pack[p, PACK_POSITION + a] = _mod(pack[p, PACK_POSITION + a], lengths[a])
