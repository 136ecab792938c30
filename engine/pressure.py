"""Pressure Poisson equation and projection, eqs (9)-(11) of method.md.

lap phi = div u*** / (zeta_k dt)                                                   (9)
u^k = u*** - zeta_k dt grad phi                                                    (10)
p^k = p^{k-1} + phi                                                                (11)

(kinematic pressure: rho_f is folded into p). The 7-point Laplacian is diagonalised exactly by a
discrete Fourier transform along periodic axes and a DCT-II along walled axes (homogeneous
Neumann), with eigenvalues (2 cos theta - 2) / dx^2, theta = 2 pi m / n or pi m / n (the modified
wavenumbers), so the divergence after (10) is at round-off.
"""

from __future__ import annotations

import numpy as np
import scipy.fft as sfft
from numba import get_num_threads, njit, prange

from .boundary import PRESSURE, fill_ghosts
from .grid import Grid


@njit(parallel=True, cache=True)
def divergence(u: np.ndarray, v: np.ndarray, w: np.ndarray, dx: float, scale: float,
               out: np.ndarray) -> None:
    """out[c] = scale * ((u_i - u_{i-1}) + (v_j - v_{j-1}) + (w_k - w_{k-1})) / dx at cell c."""
    nx, ny, nz = out.shape
    f = scale / dx
    for i in prange(nx):
        for j in range(ny):
            for k in range(nz):
                out[i, j, k] = f * (u[i + 1, j + 1, k + 1] - u[i, j + 1, k + 1]
                                    + v[i + 1, j + 1, k + 1] - v[i + 1, j, k + 1]
                                    + w[i + 1, j + 1, k + 1] - w[i + 1, j + 1, k])


@njit(parallel=True, cache=True)
def correct(u: np.ndarray, v: np.ndarray, w: np.ndarray, p: np.ndarray, phi: np.ndarray,
            dx: float, zeta_dt: float) -> None:
    """(10) and (11) on the interior; phi is padded with filled ghosts."""
    nx, ny, nz = u.shape[0] - 2, u.shape[1] - 2, u.shape[2] - 2
    f = zeta_dt / dx
    for i in prange(1, nx + 1):
        for j in range(1, ny + 1):
            for k in range(1, nz + 1):
                c = phi[i, j, k]
                u[i, j, k] -= f * (phi[i + 1, j, k] - c)
                v[i, j, k] -= f * (phi[i, j + 1, k] - c)
                w[i, j, k] -= f * (phi[i, j, k + 1] - c)
                p[i, j, k] += c


@njit(parallel=True, cache=True)
def _divide(hat: np.ndarray, eig: np.ndarray) -> None:
    for i in prange(hat.shape[0]):
        for j in range(hat.shape[1]):
            for k in range(hat.shape[2]):
                e = eig[i, j, k]
                hat[i, j, k] = hat[i, j, k] / e if e != 0.0 else 0.0


@njit(parallel=True, cache=True)
def _to_padded(src: np.ndarray, dst: np.ndarray) -> None:
    for i in prange(src.shape[0]):
        for j in range(src.shape[1]):
            for k in range(src.shape[2]):
                dst[i + 1, j + 1, k + 1] = src[i, j, k]


class PoissonSolver:
    """Exact solver of the discrete Poisson equation on the grid (FFT / DCT-II per axis)."""

    def __init__(self, grid: Grid) -> None:
        self.grid = grid
        self.walled = np.array([not p for p in grid.periodic], dtype=np.int64)
        self.periodic_axes = tuple(a for a in range(3) if grid.periodic[a])
        self.wall_axes = tuple(a for a in range(3) if not grid.periodic[a])
        self.rhs = np.zeros(grid.shape)
        self.phi = grid.zeros()
        eig = np.zeros(self._spectral_shape())
        for a in range(3):
            n = grid.shape[a]
            m = np.arange(eig.shape[a])
            theta = (2.0 * np.pi * m / n) if grid.periodic[a] else (np.pi * m / n)
            lam = (2.0 * np.cos(theta) - 2.0) / grid.dx**2
            shape = [1, 1, 1]
            shape[a] = -1
            eig = eig + lam.reshape(shape)
        self.eig = eig

    def _spectral_shape(self) -> tuple[int, int, int]:
        shape = list(self.grid.shape)
        if self.periodic_axes:
            last = self.periodic_axes[-1]
            shape[last] = shape[last] // 2 + 1
        return tuple(shape)  # type: ignore[return-value]

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        """Return phi (unpadded) with lap phi = rhs; the mean of phi is zero."""
        workers = get_num_threads()
        hat = rhs
        if self.wall_axes:
            hat = sfft.dctn(hat, type=2, axes=self.wall_axes, workers=workers)
        if self.periodic_axes:
            hat = sfft.rfftn(hat, axes=self.periodic_axes, workers=workers)
        if not np.iscomplexobj(hat):
            hat = np.ascontiguousarray(hat)
        _divide(hat, self.eig)
        if self.periodic_axes:
            shape = [self.grid.shape[a] for a in self.periodic_axes]
            hat = sfft.irfftn(hat, s=shape, axes=self.periodic_axes, workers=workers)
        if self.wall_axes:
            hat = sfft.idctn(hat, type=2, axes=self.wall_axes, workers=workers)
        return hat

    def project(self, u: np.ndarray, v: np.ndarray, w: np.ndarray, p: np.ndarray,
                zeta_dt: float) -> None:
        """Make (u, v, w) discretely divergence-free, (9)-(11); ghosts of u, v, w filled."""
        divergence(u, v, w, self.grid.dx, 1.0 / zeta_dt, self.rhs)
        phi = self.solve(self.rhs)
        _to_padded(np.ascontiguousarray(phi), self.phi)
        fill_ghosts(self.phi, PRESSURE, self.walled)
        correct(u, v, w, p, self.phi, self.grid.dx, zeta_dt)
