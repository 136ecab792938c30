"""Advection-diffusion and the RK3 predictor on the device, eqs (5)-(6) of method.md.

rhs = -div(u u) + nu lap u                                                        (6)
u*  = u^{k-1} + dt (alpha_k rhs^{k-1} + beta_k rhs^{k-2} - zeta_k grad p^{k-1}) + zeta_k dt G_x (5)

engine/fluid.predictor's arithmetic, term for term (so the two agree to round-off), one cell per
index of a grid-stride loop; and the reduction max(|u| + |v| + |w|) of the CFL time step and the
guard.
"""

from __future__ import annotations

import math
from typing import Any

from numba import cuda

from .device import as_xp, launch, zeros


@cuda.jit(cache=True)
def predictor_kernel(u: Any, v: Any, w: Any, p: Any, us: Any, vs: Any, ws: Any,
                     ru: Any, rv: Any, rw: Any, nu: float, dx: float, dt: float, alpha: float,
                     beta: float, zeta: float, gx: float) -> None:
    """u* of (5) into (us, vs, ws), rhs^{k-1} of (6) over rhs^{k-2} in (ru, rv, rw), at every
    interior cell (i, j, k); reads u, v, w, p with filled ghosts."""
    nx, ny, nz = u.shape[0] - 2, u.shape[1] - 2, u.shape[2] - 2
    idx = 1.0 / dx
    idx2 = nu / (dx * dx)
    n_yz = ny * nz
    for cell in range(cuda.grid(1), nx * n_yz, cuda.gridsize(1)):
        i = cell // n_yz + 1
        j = (cell - (i - 1) * n_yz) // nz + 1
        k = cell - (i - 1) * n_yz - (j - 1) * nz + 1
        uc = u[i, j, k]
        vc = v[i, j, k]
        wc = w[i, j, k]
        # x-momentum at the u face (i, j, k)
        ue = 0.5 * (uc + u[i + 1, j, k])
        uw = 0.5 * (u[i - 1, j, k] + uc)
        un = 0.5 * (uc + u[i, j + 1, k])
        usn = 0.5 * (u[i, j - 1, k] + uc)
        ut = 0.5 * (uc + u[i, j, k + 1])
        ub = 0.5 * (u[i, j, k - 1] + uc)
        vn = 0.5 * (vc + v[i + 1, j, k])
        vsn = 0.5 * (v[i, j - 1, k] + v[i + 1, j - 1, k])
        wt = 0.5 * (wc + w[i + 1, j, k])
        wb = 0.5 * (w[i, j, k - 1] + w[i + 1, j, k - 1])
        adv = (ue * ue - uw * uw + vn * un - vsn * usn + wt * ut - wb * ub) * idx
        lap = (u[i + 1, j, k] + u[i - 1, j, k] + u[i, j + 1, k] + u[i, j - 1, k]
               + u[i, j, k + 1] + u[i, j, k - 1] - 6.0 * uc) * idx2
        r = lap - adv
        us[i, j, k] = uc + dt * (alpha * r + beta * ru[i, j, k]
                                 - zeta * (p[i + 1, j, k] - p[i, j, k]) * idx + zeta * gx)
        ru[i, j, k] = r
        # y-momentum at the v face (i, j, k)
        ve = 0.5 * (vc + v[i + 1, j, k])
        vw = 0.5 * (v[i - 1, j, k] + vc)
        vnn = 0.5 * (vc + v[i, j + 1, k])
        vss = 0.5 * (v[i, j - 1, k] + vc)
        vt = 0.5 * (vc + v[i, j, k + 1])
        vb = 0.5 * (v[i, j, k - 1] + vc)
        ue2 = 0.5 * (uc + u[i, j + 1, k])
        uw2 = 0.5 * (u[i - 1, j, k] + u[i - 1, j + 1, k])
        wt2 = 0.5 * (wc + w[i, j + 1, k])
        wb2 = 0.5 * (w[i, j, k - 1] + w[i, j + 1, k - 1])
        adv = (ue2 * ve - uw2 * vw + vnn * vnn - vss * vss + wt2 * vt - wb2 * vb) * idx
        lap = (v[i + 1, j, k] + v[i - 1, j, k] + v[i, j + 1, k] + v[i, j - 1, k]
               + v[i, j, k + 1] + v[i, j, k - 1] - 6.0 * vc) * idx2
        r = lap - adv
        vs[i, j, k] = vc + dt * (alpha * r + beta * rv[i, j, k]
                                 - zeta * (p[i, j + 1, k] - p[i, j, k]) * idx)
        rv[i, j, k] = r
        # z-momentum at the w face (i, j, k)
        we = 0.5 * (wc + w[i + 1, j, k])
        ww = 0.5 * (w[i - 1, j, k] + wc)
        wn = 0.5 * (wc + w[i, j + 1, k])
        wsn = 0.5 * (w[i, j - 1, k] + wc)
        wtt = 0.5 * (wc + w[i, j, k + 1])
        wbb = 0.5 * (w[i, j, k - 1] + wc)
        ue3 = 0.5 * (uc + u[i, j, k + 1])
        uw3 = 0.5 * (u[i - 1, j, k] + u[i - 1, j, k + 1])
        vn3 = 0.5 * (vc + v[i, j, k + 1])
        vs3 = 0.5 * (v[i, j - 1, k] + v[i, j - 1, k + 1])
        adv = (ue3 * we - uw3 * ww + vn3 * wn - vs3 * wsn + wtt * wtt - wbb * wbb) * idx
        lap = (w[i + 1, j, k] + w[i - 1, j, k] + w[i, j + 1, k] + w[i, j - 1, k]
               + w[i, j, k + 1] + w[i, j, k - 1] - 6.0 * wc) * idx2
        r = lap - adv
        ws[i, j, k] = wc + dt * (alpha * r + beta * rw[i, j, k]
                                 - zeta * (p[i, j, k + 1] - p[i, j, k]) * idx)
        rw[i, j, k] = r


def predictor(u: Any, v: Any, w: Any, p: Any, us: Any, vs: Any, ws: Any, ru: Any, rv: Any,
              rw: Any, nu: float, dx: float, dt: float, alpha: float, beta: float, zeta: float,
              gx: float) -> None:
    """engine/fluid.predictor on device arrays."""
    n = (u.shape[0] - 2) * (u.shape[1] - 2) * (u.shape[2] - 2)
    predictor_kernel[launch(n)](u, v, w, p, us, vs, ws, ru, rv, rw, nu, dx, dt, alpha, beta,
                                zeta, gx)


@cuda.jit(cache=True)
def line_max_speed(u: Any, v: Any, w: Any, out: Any) -> None:
    """out[j, k] = max over i of |u| + |v| + |w| on the interior line (j, k) (NaN once a value
    is not finite), as engine/fluid.max_speed."""
    nx, ny, nz = u.shape[0] - 2, u.shape[1] - 2, u.shape[2] - 2
    for line in range(cuda.grid(1), ny * nz, cuda.gridsize(1)):
        j = line // nz + 1
        k = line - (j - 1) * nz + 1
        m = 0.0
        for i in range(1, nx + 1):
            s = abs(u[i, j, k]) + abs(v[i, j, k]) + abs(w[i, j, k])
            if not s <= 1e300:
                m = math.nan
            elif s > m:
                m = s
        out[j - 1, k - 1] = m


class MaxSpeed:
    """max(|u| + |v| + |w|) over the interior (NaN if a value is not finite): a kernel per line
    along x, then the device's max over the lines (one number back to the host)."""

    def __init__(self, shape: tuple[int, int, int]) -> None:
        self.lines = zeros(shape[1:])

    def __call__(self, u: Any, v: Any, w: Any) -> float:
        line_max_speed[launch(self.lines.size)](u, v, w, self.lines)
        return float(as_xp(self.lines).max())
