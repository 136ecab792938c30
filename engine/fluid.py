"""Advection-diffusion and the RK3 predictor, eqs (5)-(6) of method.md.

rhs = -div(u u) + nu lap u                                                        (6)
u*  = u^{k-1} + dt (alpha_k rhs^{k-1} + beta_k rhs^{k-2} - zeta_k grad p^{k-1}) + zeta_k dt G_x (5)

Second-order central differences in divergence form on the staggered grid (as CaNS ``momxad``),
p kinematic (p / rho_f), G_x the uniform body force of the flow-rate control (x only).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit, prange

STENCIL_FASTMATH = {"contract", "reassoc", "nsz", "arcp"}
"""LLVM may fuse multiply-adds and reorder the stencil sums of the predictor (0.72 of its time,
float64 and float32 alike: docs/performance.md), but keeps IEEE NaN and infinity, so a blow-up
still reaches the guard. The round-off changes, the same in every run (resume stays bit for bit)."""


@njit(parallel=True, cache=True, fastmath=STENCIL_FASTMATH)
def predictor(u: np.ndarray, v: np.ndarray, w: np.ndarray, p: np.ndarray,
              us: np.ndarray, vs: np.ndarray, ws: np.ndarray,
              ru: np.ndarray, rv: np.ndarray, rw: np.ndarray,
              nu: float, dx: float, dt: float, alpha: float, beta: float, zeta: float,
              gx: float, k_first: np.ndarray, k_last: np.ndarray) -> None:
    """Write u* of (5) into (us, vs, ws) and replace the stored rhs^{k-2} (ru, rv, rw) by rhs^{k-1}.

    Reads u, v, w, p with filled ghosts; writes the cells k_first[j] <= k <= k_last[j] of every
    row (i, j) of the interior (``RowExtent``: all of 1..n in a box; in the pipe the cells where
    any component is fluid, the others being held at U = 0 by the wall's forcing (7), which
    writes them next). The arithmetic is in the fields' type (the scalars and constants are cast
    to it once), so that float32 fields are stepped in float32 without conversions in the loop.
    """
    nx, ny = u.shape[0] - 2, u.shape[1] - 2
    real = u.dtype.type
    h = real(0.5)
    six = real(6.0)
    idx = real(1.0 / dx)
    idx2 = real(nu / (dx * dx))
    dt = real(dt)
    alpha = real(alpha)
    beta = real(beta)
    zeta = real(zeta)
    gx = real(gx)
    for i in prange(1, nx + 1):
        for j in range(1, ny + 1):
            for k in range(k_first[j], k_last[j] + 1):
                uc = u[i, j, k]
                vc = v[i, j, k]
                wc = w[i, j, k]
                # x-momentum at the u face (i, j, k)
                ue = h * (uc + u[i + 1, j, k])
                uw = h * (u[i - 1, j, k] + uc)
                un = h * (uc + u[i, j + 1, k])
                usn = h * (u[i, j - 1, k] + uc)
                ut = h * (uc + u[i, j, k + 1])
                ub = h * (u[i, j, k - 1] + uc)
                vn = h * (vc + v[i + 1, j, k])
                vsn = h * (v[i, j - 1, k] + v[i + 1, j - 1, k])
                wt = h * (wc + w[i + 1, j, k])
                wb = h * (w[i, j, k - 1] + w[i + 1, j, k - 1])
                adv = (ue * ue - uw * uw + vn * un - vsn * usn + wt * ut - wb * ub) * idx
                lap = (u[i + 1, j, k] + u[i - 1, j, k] + u[i, j + 1, k] + u[i, j - 1, k]
                       + u[i, j, k + 1] + u[i, j, k - 1] - six * uc) * idx2
                r = lap - adv
                us[i, j, k] = uc + dt * (alpha * r + beta * ru[i, j, k]
                                         - zeta * (p[i + 1, j, k] - p[i, j, k]) * idx + zeta * gx)
                ru[i, j, k] = r
                # y-momentum at the v face (i, j, k)
                ve = h * (vc + v[i + 1, j, k])
                vw = h * (v[i - 1, j, k] + vc)
                vnn = h * (vc + v[i, j + 1, k])
                vss = h * (v[i, j - 1, k] + vc)
                vt = h * (vc + v[i, j, k + 1])
                vb = h * (v[i, j, k - 1] + vc)
                ue2 = h * (uc + u[i, j + 1, k])
                uw2 = h * (u[i - 1, j, k] + u[i - 1, j + 1, k])
                wt2 = h * (wc + w[i, j + 1, k])
                wb2 = h * (w[i, j, k - 1] + w[i, j + 1, k - 1])
                adv = (ue2 * ve - uw2 * vw + vnn * vnn - vss * vss + wt2 * vt - wb2 * vb) * idx
                lap = (v[i + 1, j, k] + v[i - 1, j, k] + v[i, j + 1, k] + v[i, j - 1, k]
                       + v[i, j, k + 1] + v[i, j, k - 1] - six * vc) * idx2
                r = lap - adv
                vs[i, j, k] = vc + dt * (alpha * r + beta * rv[i, j, k]
                                         - zeta * (p[i, j + 1, k] - p[i, j, k]) * idx)
                rv[i, j, k] = r
                # z-momentum at the w face (i, j, k)
                we = h * (wc + w[i + 1, j, k])
                ww = h * (w[i - 1, j, k] + wc)
                wn = h * (wc + w[i, j + 1, k])
                wsn = h * (w[i, j - 1, k] + wc)
                wtt = h * (wc + w[i, j, k + 1])
                wbb = h * (w[i, j, k - 1] + wc)
                ue3 = h * (uc + u[i, j, k + 1])
                uw3 = h * (u[i - 1, j, k] + u[i - 1, j, k + 1])
                vn3 = h * (vc + v[i, j, k + 1])
                vs3 = h * (v[i, j - 1, k] + v[i, j - 1, k + 1])
                adv = (ue3 * we - uw3 * ww + vn3 * wn - vs3 * wsn + wtt * wtt - wbb * wbb) * idx
                lap = (w[i + 1, j, k] + w[i - 1, j, k] + w[i, j + 1, k] + w[i, j - 1, k]
                       + w[i, j, k + 1] + w[i, j, k - 1] - six * wc) * idx2
                r = lap - adv
                ws[i, j, k] = wc + dt * (alpha * r + beta * rw[i, j, k]
                                         - zeta * (p[i, j, k + 1] - p[i, j, k]) * idx)
                rw[i, j, k] = r


@dataclass(frozen=True)
class RowExtent:
    """Cells of a cross-section by rows: k_first[j] <= k <= k_last[j] of row j (padded
    indices; a row with k_first > k_last has none). The predictor reads rows 1..ny of it."""

    k_first: np.ndarray
    k_last: np.ndarray

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(k_first, k_last), the predictor's last two arguments."""
        return self.k_first, self.k_last

    @classmethod
    def of_points(cls, j: np.ndarray, k: np.ndarray, rows: int | None = None) -> RowExtent:
        """Rows 0..rows-1 (default max(j)) holding the cross-section points (j, k), listed row by
        row with k rising and without gaps (as ``np.nonzero`` lists a convex set): a loop over
        the rows and k_first..k_last visits the points in their order."""
        first = np.ones(int(j.max(initial=0)) + 1 if rows is None else rows, dtype=np.int64)
        last = np.zeros_like(first)
        rows, start, count = np.unique(j, return_index=True, return_counts=True)
        first[rows], last[rows] = k[start], k[start] + count - 1
        if not (np.array_equal(np.sort(j, kind="stable"), j)
                and np.array_equal(np.repeat(first[rows], count) + np.arange(j.size)
                                   - np.repeat(start, count), k)):
            raise ValueError("cross-section points: each row must be one run of k")
        return cls(first, last)

    @classmethod
    def whole(cls, shape: tuple[int, int, int]) -> RowExtent:
        """Every interior cell of a grid of ``shape`` (nx, ny, nz)."""
        ny, nz = shape[1], shape[2]
        return cls(np.ones(ny + 2, dtype=np.int64), np.full(ny + 2, nz, dtype=np.int64))


@njit(parallel=True, cache=True)
def copy_field(dst: np.ndarray, src: np.ndarray) -> None:
    """dst = src, plane by plane over the threads (half the time of one-threaded ``np.copyto``
    on two cores)."""
    for i in prange(src.shape[0]):
        dst[i] = src[i]


@njit(parallel=True, cache=True)
def kinetic_energy(u: np.ndarray, v: np.ndarray, w: np.ndarray) -> float:
    """Mean of (u^2 + v^2 + w^2) / 2 over the cells, each face value averaged to the centre."""
    nx, ny, nz = u.shape[0] - 2, u.shape[1] - 2, u.shape[2] - 2
    total = 0.0
    for i in prange(1, nx + 1):
        for j in range(1, ny + 1):
            for k in range(1, nz + 1):
                uc = 0.5 * (u[i, j, k] + u[i - 1, j, k])
                vc = 0.5 * (v[i, j, k] + v[i, j - 1, k])
                wc = 0.5 * (w[i, j, k] + w[i, j, k - 1])
                total += 0.5 * (uc * uc + vc * vc + wc * wc)
    return total / (nx * ny * nz)


@njit(parallel=True, cache=True)
def max_speed(u: np.ndarray, v: np.ndarray, w: np.ndarray) -> float:
    """max(|u|/dx + |v|/dx + |w|/dx) * dx over the interior, NaN if any value is not finite."""
    nx, ny, nz = u.shape[0] - 2, u.shape[1] - 2, u.shape[2] - 2
    worst = np.zeros(nx)
    for i in prange(1, nx + 1):
        m = 0.0
        for j in range(1, ny + 1):
            for k in range(1, nz + 1):
                s = abs(u[i, j, k]) + abs(v[i, j, k]) + abs(w[i, j, k])
                if not s <= 1e300:
                    m = np.nan
                elif s > m:
                    m = s
        worst[i - 1] = m
    return worst.max() if not np.isnan(worst).any() else np.nan
