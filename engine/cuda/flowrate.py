"""Constant flow rate on the device: engine/flowrate.py's correction (method.md section 3).

    Q = sum_{j,k in fluid} u dy dz  (mean over x),     u += (Q_target - Q) / A_d,
    G_x <- G_x + (Q_target - Q) / (A_d zeta_k dt),

Q by a kernel per fluid line along x (its sum over i) and the device's sum over the lines; the
one number Q comes back to the host, which keeps G_x (the predictor's body force) as the CPU
model does; the uniform correction is a kernel over the fluid points, then the ghosts of u.
"""

from __future__ import annotations

from typing import Any

from numba import cuda

from ..flowrate import FlowRateControl
from .boundary import fill_ghosts
from .device import as_xp, launch, to_device, zeros


@cuda.jit(cache=True)
def line_sums(u: Any, fj: Any, fk: Any, out: Any) -> None:
    """out[m] = sum over i of u[i, fj_m, fk_m], the fluid line m along x (Q = dx^2 / nx times
    the sum over m, method.md section 3)."""
    nx = u.shape[0] - 2
    for m in range(cuda.grid(1), fj.size, cuda.gridsize(1)):
        s = 0.0
        for i in range(1, nx + 1):
            s += u[i, fj[m], fk[m]]
        out[m] = s


@cuda.jit(cache=True)
def add_uniform(u: Any, fj: Any, fk: Any, delta: float) -> None:
    """u += delta = (Q_target - Q) / A_d at every fluid point of every cross-section."""
    nx = u.shape[0] - 2
    n = fj.size
    for idx in range(cuda.grid(1), nx * n, cuda.gridsize(1)):
        i = idx // n
        m = idx - i * n
        u[i + 1, fj[m], fk[m]] += delta


class DeviceFlowRate(FlowRateControl):
    """``engine.flowrate.FlowRateControl`` with the flow rate and the correction on device
    arrays (its state, G_x, and its checkpoint arrays stay on the host)."""

    def __init__(self, host: FlowRateControl) -> None:
        self.__dict__.update(host.__dict__)
        self.d_fj, self.d_fk = to_device(host.fj), to_device(host.fk)
        self.sums = zeros(host.fj.size)

    def flow_rate(self, u: Any) -> float:
        """Q of the device field u."""
        line_sums[launch(self.sums.size)](u, self.d_fj, self.d_fk, self.sums)
        return float(as_xp(self.sums).sum()) * self.dx * self.dx / (u.shape[0] - 2)

    def correct(self, u: Any, zeta_dt: float) -> None:
        delta = (self.target - self.flow_rate(u)) / self.discrete_area
        add_uniform[launch((u.shape[0] - 2) * self.sums.size)](u, self.d_fj, self.d_fk, delta)
        fill_ghosts((u,), (0,), self.walled)
        self.gx += delta / zeta_dt
