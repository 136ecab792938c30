"""Constant flow rate by a uniform streamwise pressure gradient (method.md section 3).

After each stage the uniform body force G_x is corrected so that the flow rate through the
fluid cross-section equals the target Q = U_b A (A = pi R^2 for the pipe, the box cross-section
otherwise):

    Q = sum_{j,k in fluid} u dy dz  (mean over x),     u += (Q_target - Q) / A_d,
    G_x <- G_x + (Q_target - Q) / (A_d zeta_k dt),

with A_d the discrete fluid area. A correction uniform on each grid line along x is
divergence-free, so the projection is not undone; the ghost layers of u are refilled after it.
-dp/dx = rho_f G_x is the friction loss.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from numba import njit, prange

from .boundary import fill_ghosts
from .fluid import RowExtent
from .model import StageModel
from .rk3 import ZETA


@njit(parallel=True, cache=True)
def flow_rate(u: np.ndarray, k_first: np.ndarray, k_last: np.ndarray, dx: float) -> float:
    """Q = mean over i of sum_{(j,k) fluid} u[i, j, k] dx^2, the fluid of row (i, j) being
    k_first[j] <= k <= k_last[j]."""
    nx = u.shape[0] - 2
    total = 0.0
    for i in prange(1, nx + 1):
        s = 0.0
        for j in range(k_first.size):
            for k in range(k_first[j], k_last[j] + 1):
                s += u[i, j, k]
        total += s
    return total * dx * dx / nx


@njit(parallel=True, cache=True)
def add_uniform(u: np.ndarray, k_first: np.ndarray, k_last: np.ndarray, delta: float) -> None:
    """u += delta at the fluid points, rows as in ``flow_rate``."""
    nx = u.shape[0] - 2
    for i in prange(1, nx + 1):
        for j in range(k_first.size):
            for k in range(k_first[j], k_last[j] + 1):
                u[i, j, k] += delta


class FlowRateControl(StageModel):
    """Holds the flow rate at ``bulk_velocity * area`` and records the pressure gradient: ``gx``
    of the last stage, and ``gx_step``, the zeta-weighted mean over the stages of the step."""

    name = "correction"

    def __init__(self, fluid_j: np.ndarray, fluid_k: np.ndarray, dx: float, area: float,
                 bulk_velocity: float, walled: np.ndarray) -> None:
        self.fj, self.fk, self.dx = fluid_j, fluid_k, dx
        self.rows = RowExtent.of_points(fluid_j, fluid_k)
        self.walled = walled
        self.discrete_area = fluid_j.size * dx * dx
        self.target = bulk_velocity * area
        self.gx = 0.0
        self.gx_step = 0.0

    def stage(self, u: np.ndarray, v: np.ndarray, w: np.ndarray, k: int, zeta_dt: float) -> None:
        """After the projection of stage k: the flow rate corrected, gx_step accumulated."""
        self.correct(u, zeta_dt)
        self.gx_step = (0.0 if k == 0 else self.gx_step) + ZETA[k] * self.gx

    def state_arrays(self) -> dict[str, np.ndarray]:
        return {"gx": np.array([self.gx, self.gx_step])}

    def load_state(self, state: Mapping[str, np.ndarray]) -> None:
        self.gx, self.gx_step = (float(x) for x in state["gx"])

    def correct(self, u: np.ndarray, zeta_dt: float) -> None:
        delta = (self.target - flow_rate(u, *self.rows.bounds, self.dx)) / self.discrete_area
        add_uniform(u, *self.rows.bounds, delta)
        fill_ghosts(u, 0, self.walled)
        self.gx += delta / zeta_dt

    def flow_rate(self, u: np.ndarray) -> float:
        return flow_rate(u, *self.rows.bounds, self.dx)
