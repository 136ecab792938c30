"""The projection on the device, eqs (9)-(11) of method.md.

lap phi = div u*** / (zeta_k dt)                                                   (9)
u^k = u*** - zeta_k dt grad phi                                                    (10)
p^k = p^{k-1} + phi                                                                (11)

As engine/pressure.PoissonSolver: the divergence by a kernel; the y-z transforms (DCT-II along
walled axes, r2c along periodic ones, and back) by ``cupyx.scipy.fft`` on a GPU, scipy.fft under
the simulator; along x, for every pair of wavenumbers (m_y, m_z) but (0, 0), the line

    phi_{i-1} - (2 + mu) phi_i + phi_{i+1} = dx^2 rhs_i,   mu = -dx^2 (lambda_y + lambda_z),

solved by Thomas elimination (cyclic by Sherman-Morrison when x is periodic) in a kernel, one
thread per line, with the host solver's factors copied to the device once; the singular pair
(0, 0) on the host (its n values, by the host solver's transform along x); then (10), (11) in the
correction kernel and the ghosts of u, v, w, p. Grids with two or fewer cells along x transform
all three axes and divide by the eigenvalues, as on the host.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numba import cuda

from ..boundary import PRESSURE
from ..grid import Grid
from ..pressure import PoissonSolver
from .boundary import fill_along
from .device import as_xp, fft, launch, to_device, to_host, xp, zeros


@cuda.jit(cache=True)
def divergence_kernel(u: Any, v: Any, w: Any, dx: float, scale: float, out: Any) -> None:
    """out[c] = scale ((u_i - u_{i-1}) + (v_j - v_{j-1}) + (w_k - w_{k-1})) / dx, the right-hand
    side of (9) with scale = 1 / (zeta_k dt)."""
    nx, ny, nz = out.shape
    f = scale / dx
    n_yz = ny * nz
    for cell in range(cuda.grid(1), nx * n_yz, cuda.gridsize(1)):
        i = cell // n_yz
        j = (cell - i * n_yz) // nz
        k = cell - i * n_yz - j * nz
        out[i, j, k] = f * (u[i + 1, j + 1, k + 1] - u[i, j + 1, k + 1]
                            + v[i + 1, j + 1, k + 1] - v[i + 1, j, k + 1]
                            + w[i + 1, j + 1, k + 1] - w[i + 1, j + 1, k])


@cuda.jit(cache=True)
def solve_lines(d: Any, inv: Any, z: Any, gamma: Any, fact: Any, h2: float,
                cyclic: bool) -> None:
    """In place along axis 0, one thread per line (j, k) but (0, 0): Thomas elimination of
    phi_{i-1} + b_i phi_i + phi_{i+1} = h2 d_i with inv_i = 1 / (b_i - inv_{i-1}),

        d'_i = (h2 d_i - d'_{i-1}) inv_i,   phi_{n-1} = d'_{n-1},   phi_i = d'_i - inv_i phi_{i+1},

    then, when cyclic, phi -= (phi_0 + phi_{n-1} / gamma) fact z (Sherman-Morrison)."""
    n, ny, nz = d.shape
    for line in range(cuda.grid(1), ny * nz, cuda.gridsize(1)):
        j = line // nz
        k = line - j * nz
        if line == 0:
            continue
        d[0, j, k] = h2 * d[0, j, k] * inv[0, j, k]
        for i in range(1, n):
            d[i, j, k] = (h2 * d[i, j, k] - d[i - 1, j, k]) * inv[i, j, k]
        for i in range(n - 2, -1, -1):
            d[i, j, k] -= inv[i, j, k] * d[i + 1, j, k]
        if cyclic:
            s = (d[0, j, k] + d[n - 1, j, k] / gamma[j, k]) * fact[j, k]
            for i in range(n):
                d[i, j, k] -= s * z[i, j, k]


@cuda.jit(cache=True)
def divide(hat: Any, eig: Any) -> None:
    """hat / eig on the spectral grid (0 where eig = 0: the mean of phi)."""
    n0, n1, n2 = hat.shape
    for cell in range(cuda.grid(1), n0 * n1 * n2, cuda.gridsize(1)):
        i = cell // (n1 * n2)
        j = (cell - i * n1 * n2) // n2
        k = cell - i * n1 * n2 - j * n2
        e = eig[i, j, k]
        hat[i, j, k] = hat[i, j, k] / e if e != 0.0 else 0.0


@cuda.jit(cache=True)
def correct_kernel(u: Any, v: Any, w: Any, p: Any, phi: Any, wx: int, wy: int, wz: int,
                   dx: float, zeta_dt: float) -> None:
    """(10) and (11) at every interior cell: u -= zeta_k dt (phi_{+1} - phi) / dx along each
    axis, p += phi; phi unpadded, its neighbour past the last cell cell 0 (periodic) or the last
    cell itself (walled, the even mirror of (9)'s Neumann condition), as engine/pressure.correct.
    One cell an index, k fastest (coalesced); the ghosts follow, z, y, x."""
    nx, ny, nz = phi.shape
    f = zeta_dt / dx
    n_yz = ny * nz
    for cell in range(cuda.grid(1), nx * n_yz, cuda.gridsize(1)):
        i = cell // n_yz
        j = (cell - i * n_yz) // nz
        k = cell - i * n_yz - j * nz
        ip = i + 1 if i + 1 < nx else (nx - 1 if wx else 0)
        jp = j + 1 if j + 1 < ny else (ny - 1 if wy else 0)
        kp = k + 1 if k + 1 < nz else (nz - 1 if wz else 0)
        c = phi[i, j, k]
        u[i + 1, j + 1, k + 1] -= f * (phi[ip, j, k] - c)
        v[i + 1, j + 1, k + 1] -= f * (phi[i, jp, k] - c)
        w[i + 1, j + 1, k + 1] -= f * (phi[i, j, kp] - c)
        p[i + 1, j + 1, k + 1] += c


class DevicePoisson:
    """``engine.pressure.PoissonSolver`` (its scipy.fft form: normalised transforms, h^2 =
    dx^2) on device arrays; the host solver built once gives the line factors."""

    def __init__(self, grid: Grid) -> None:
        self.grid = grid
        self.host = host = PoissonSolver(grid, backend="scipy")
        self.walled = host.walled
        self.lines = host.lines
        self.axes = host._axes()
        if self.lines:
            self.inv, self.z, self.gamma, self.fact = (
                to_device(np.ascontiguousarray(a)) for a in (host.inv, host.z, host.gamma,
                                                             host.fact))
        else:
            self.eig = to_device(np.ascontiguousarray(host.eig))
        self.rhs = zeros(grid.shape)

    def solve(self, rhs: Any) -> Any:
        """phi (unpadded, a new array of ``xp()``) with lap phi = rhs, mean zero."""
        walled, periodic = self.axes
        tr = fft()
        hat = as_xp(rhs)
        if walled:
            hat = tr.dctn(hat, type=2, axes=walled)
        if periodic:
            hat = tr.rfftn(hat, axes=periodic)
        hat = xp().ascontiguousarray(hat)
        if self.lines:
            line = self.host._x_line(to_host(hat[:, 0, 0]))
            n_lines = hat.shape[1] * hat.shape[2]
            solve_lines[launch(n_lines)](hat, self.inv, self.z, self.gamma, self.fact,
                                         self.grid.dx**2, self.host.cyclic)
            hat[:, 0, 0] = xp().asarray(line)
        else:
            divide[launch(hat.size)](hat, self.eig)
        if periodic:
            hat = tr.irfftn(hat, s=[self.grid.shape[a] for a in periodic], axes=periodic)
        if walled:
            hat = tr.idctn(hat, type=2, axes=walled)
        return xp().ascontiguousarray(hat)

    def project(self, u: Any, v: Any, w: Any, p: Any, zeta_dt: float) -> None:
        """Make (u, v, w) discretely divergence-free, (9)-(11): ghosts of u, v, w filled on
        entry, those of u, v, w and p on exit (z, y, x after the correction: the values of
        engine/pressure.correct, which fills them in its pass)."""
        g = self.grid
        divergence_kernel[launch(g.n_cells)](u, v, w, g.dx, 1.0 / zeta_dt, self.rhs)
        phi = self.solve(self.rhs)
        wx, wy, wz = (int(a) for a in self.walled)
        correct_kernel[launch(g.n_cells)](u, v, w, p, phi, wx, wy, wz, g.dx, zeta_dt)
        for axis in (2, 1, 0):
            fill_along((u, v, w, p), (0, 1, 2, PRESSURE), axis, self.walled)
