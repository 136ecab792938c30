"""Pressure Poisson equation and projection, eqs (9)-(11) of method.md.

lap phi = div u*** / (zeta_k dt)                                                   (9)
u^k = u*** - zeta_k dt grad phi                                                    (10)
p^k = p^{k-1} + phi                                                                (11)

(kinematic pressure: rho_f is folded into p). The 7-point Laplacian is diagonalised exactly by a
discrete Fourier transform along periodic axes and a DCT-II along walled axes (homogeneous
Neumann), with eigenvalues (2 cos theta - 2) / dx^2, theta = 2 pi m / n or pi m / n (the modified
wavenumbers), so the divergence after (10) is at round-off.

By default only y and z are transformed; along x each pair of wavenumbers (m_y, m_z) leaves the
tridiagonal system (the CaNS way)

    phi_{i-1} - (2 + mu) phi_i + phi_{i+1} = dx^2 rhs_i,   mu = -dx^2 (lambda_y + lambda_z) >= 0,

cyclic when x is periodic (Sherman-Morrison), with phi_0 = phi_1 and phi_{n+1} = phi_n when x is
walled, solved directly (Thomas) with the elimination factors computed once. The pair (0, 0),
singular, is solved by a transform along x with its mean set to zero.

The transforms are pyFFTW's (FFTW plans built once per solver with FFTW_MEASURE from saved
wisdom, ``PLANNER``, on aligned buffers the solver keeps, with Numba's thread count on large
grids, ``CELLS_PER_FFTW_THREAD``): REDFT10 (DCT-II)
along walled axes in place, r2c along periodic ones, and back with c2r and REDFT01 (DCT-III).
FFTW does not normalise; the factor 1 / prod(2 n_walled n_periodic) is folded into the lines
(their h^2) or the eigenvalues, so the result is scipy.fft's (``norm="backward"``) to round-off.
Without pyfftw installed, or with ``backend="scipy"``, scipy.fft does the same transforms.

In the grid's ``dtype``: float32 fields are solved with single-precision plans (float32 and
complex64 buffers, FFTW's fftwf), the line factors and eigenvalues in float32 too (half the
memory traffic of the lines, which read the factors once per solve), the (0, 0) line in float64.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from typing import Literal

import numpy as np
import scipy.fft as sfft
from numba import get_num_threads, njit, prange

from . import wisdom
from .boundary import PRESSURE, ghost_x, ghost_y, ghost_z
from .grid import Grid

try:
    import pyfftw
except ImportError:  # the scipy.fft transforms do the work
    pyfftw = None

PLANNER = "FFTW_MEASURE"
"""FFTW's planner flag. MEASURE times candidate plans: at 320 x 96 x 96 on two threads its r2c
and c2r over y-z took 3.1 + 3.0 ms against ESTIMATE's 4.5 + 8.4 (planning 0.1-0.5 s, once per
process and transform; PATIENT was no faster; docs/performance.md). Timing picks by the
machine's load, so two fresh processes may pick different plans and round off differently (seen
in one of three). The plans therefore come from saved wisdom (engine/wisdom.py): a fresh run
imports the machine's wisdom file, and a resumed run rebuilds its plans from the wisdom its
checkpoint holds, the interrupted run's, so it repeats that run bit for bit
(tests/test_pressure.py)."""

LINE_BLOCK = 8
"""Consecutive j that one iteration of ``_solve_lines``'s parallel loop sweeps together
(``PoissonSolver.line_block``): each step along x then reads LINE_BLOCK * (nz / 2 + 1)
contiguous values instead of one row. At 320 x 96 x 96 (two threads, data fresh from memory)
a solve of the lines took 11.8 ms with 1, 5.5 ms with 8 and 5.5-6.1 ms with 6 to 48 on the quiet
machine; 21.2 ms with 1, 13.0 with 8 and 13.1-13.8 with 16-48 under load (bench_pressure.py,
docs/performance.md)."""

CELLS_PER_FFTW_THREAD = 2**19
"""FFTW gets one thread per this many cells, up to Numba's count: on the shared 2-core machine a
160 x 48 x 48 solve took 32-35 ns/cell with one FFTW thread against 93-120 with two (its OpenMP
threads wait on transforms too short to share); docs/performance.md."""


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
            walled: np.ndarray, dx: float, zeta_dt: float) -> None:
    """(10) and (11) on the interior, and the ghosts of u, v, w and p filled in the same pass
    (``boundary.fill_ghosts``'s rules and values: z on each line while it is in cache, y on each
    x-plane after its lines, x last over whole planes).

    phi is read unpadded (the solver's own array): its neighbour past the last cell is its
    ghost, cell 0 along a periodic axis, the last cell itself along a walled one (the even
    mirror, the Neumann condition of (9)); so phi needs no padded copy and no ghost fill."""
    nx, ny, nz = phi.shape
    f = zeta_dt / dx
    for i in prange(nx):
        ip = i + 1 if i + 1 < nx else (nx - 1 if walled[0] else 0)
        for j in range(ny):
            jp = j + 1 if j + 1 < ny else (ny - 1 if walled[1] else 0)
            for k in range(nz - 1):
                c = phi[i, j, k]
                u[i + 1, j + 1, k + 1] -= f * (phi[ip, j, k] - c)
                v[i + 1, j + 1, k + 1] -= f * (phi[i, jp, k] - c)
                w[i + 1, j + 1, k + 1] -= f * (phi[i, j, k + 1] - c)
                p[i + 1, j + 1, k + 1] += c
            k = nz - 1
            kp = nz - 1 if walled[2] else 0
            c = phi[i, j, k]
            u[i + 1, j + 1, k + 1] -= f * (phi[ip, j, k] - c)
            v[i + 1, j + 1, k + 1] -= f * (phi[i, jp, k] - c)
            w[i + 1, j + 1, k + 1] -= f * (phi[i, j, kp] - c)
            p[i + 1, j + 1, k + 1] += c
            ghost_z(u, i + 1, j + 1, 0, walled[2])
            ghost_z(v, i + 1, j + 1, 1, walled[2])
            ghost_z(w, i + 1, j + 1, 2, walled[2])
            ghost_z(p, i + 1, j + 1, PRESSURE, walled[2])
        for k in range(nz + 2):
            ghost_y(u, i + 1, k, 0, walled[1])
            ghost_y(v, i + 1, k, 1, walled[1])
            ghost_y(w, i + 1, k, 2, walled[1])
            ghost_y(p, i + 1, k, PRESSURE, walled[1])
    for j in prange(ny + 2):
        for k in range(nz + 2):
            ghost_x(u, j, k, 0, walled[0])
            ghost_x(v, j, k, 1, walled[0])
            ghost_x(w, j, k, 2, walled[0])
            ghost_x(p, j, k, PRESSURE, walled[0])


@njit(parallel=True, cache=True)
def _divide(hat: np.ndarray, eig: np.ndarray) -> None:
    for i in prange(hat.shape[0]):
        for j in range(hat.shape[1]):
            for k in range(hat.shape[2]):
                e = eig[i, j, k]
                hat[i, j, k] = hat[i, j, k] / e if e != 0.0 else 0.0


@njit(parallel=True, cache=True)
def _solve_lines(d: np.ndarray, inv: np.ndarray, z: np.ndarray, gamma: np.ndarray,
                 fact: np.ndarray, h2: float, cyclic: bool, s: np.ndarray, block: int) -> None:
    """In place along axis 0, for every (j, k) but (0, 0): Thomas elimination of
    phi_{i-1} + b_i phi_i + phi_{i+1} = h2 d_i with the factors inv_i = 1 / (b_i - inv_{i-1})

        d'_i = (h2 d_i - d'_{i-1}) inv_i,   phi_{n-1} = d'_{n-1},   phi_i = d'_i - inv_i phi_{i+1},

    then, when cyclic, phi -= (phi_0 + phi_{n-1} / gamma) fact z (Sherman-Morrison, z the
    solution for the corner vector (gamma, 0, ..., 0, 1)); ``s`` (ny, nz) is scratch.

    Axis 0 is the slowest: one parallel iteration sweeps ``block`` consecutive j at once (i
    outside), so that each step along i reads a contiguous run of ``block`` rows, not one row
    75 KB from the next (``LINE_BLOCK``); each line sees the same operations in the same order
    for any ``block``, so the same bits."""
    n, ny, nz = d.shape
    for c in prange((ny + block - 1) // block):
        ja = c * block
        je = min(ny, ja + block)
        for j in range(ja, je):
            for k in range(1 if j == 0 else 0, nz):
                d[0, j, k] = h2 * d[0, j, k] * inv[0, j, k]
        for i in range(1, n):
            for j in range(ja, je):
                for k in range(1 if j == 0 else 0, nz):
                    d[i, j, k] = (h2 * d[i, j, k] - d[i - 1, j, k]) * inv[i, j, k]
        for i in range(n - 2, -1, -1):
            for j in range(ja, je):
                for k in range(1 if j == 0 else 0, nz):
                    d[i, j, k] -= inv[i, j, k] * d[i + 1, j, k]
        if cyclic:
            for j in range(ja, je):
                for k in range(1 if j == 0 else 0, nz):
                    s[j, k] = (d[0, j, k] + d[n - 1, j, k] / gamma[j, k]) * fact[j, k]
            for i in range(n):
                for j in range(ja, je):
                    for k in range(1 if j == 0 else 0, nz):
                        d[i, j, k] -= s[j, k] * z[i, j, k]


def _complex(dtype: str | np.dtype) -> np.dtype:
    """complex64 for float32, complex128 for float64."""
    return np.result_type(dtype, np.complex64)


class PlannedTransforms:
    """pyFFTW plans over ``axes`` of one real aligned buffer ``real`` (the solver's right-hand
    side and its result): ``forward`` is REDFT10 along ``walled`` (in place), then r2c along
    ``periodic`` into ``hat`` (``real`` itself when no axis is periodic); ``inverse`` undoes it
    up to the factor ``scale`` = 1 / prod(2 n_walled n_periodic), left to the caller.

    Planned with ``PLANNER`` and the process's wisdom (the machine's file imported first);
    ``wisdom`` is the process's wisdom right after planning, which rebuilds these plans
    (``replan``, engine/wisdom.py)."""

    def __init__(self, shape: tuple[int, ...], walled: tuple[int, ...],
                 periodic: tuple[int, ...], threads: int, dtype: str = "float64") -> None:
        self.walled, self.periodic, self.threads = walled, periodic, threads
        self.real = pyfftw.zeros_aligned(shape, dtype=dtype)
        self.hat = self.real
        if periodic:
            spectral = list(shape)
            spectral[periodic[-1]] = shape[periodic[-1]] // 2 + 1
            self.hat = pyfftw.zeros_aligned(tuple(spectral), dtype=_complex(dtype))
        self.scale = 1.0 / float(np.prod([2 * shape[a] for a in walled] +
                                         [shape[a] for a in periodic]))
        before = wisdom.before_planning()
        self._plan()
        self.wisdom = wisdom.after_planning(before)

    def _plan(self, *flags: str) -> None:
        """The plans, with ``PLANNER`` and ``flags``, on the buffers (zeroed after)."""
        flags = (PLANNER, "FFTW_DESTROY_INPUT", *flags)
        walled, periodic, threads = self.walled, self.periodic, self.threads
        self._forward: list[pyfftw.FFTW] = []
        self._inverse: list[pyfftw.FFTW] = []
        if walled:
            self._forward.append(pyfftw.FFTW(
                self.real, self.real, axes=walled, direction=["FFTW_REDFT10"] * len(walled),
                flags=flags, threads=threads))
            self._inverse.append(pyfftw.FFTW(
                self.real, self.real, axes=walled, direction=["FFTW_REDFT01"] * len(walled),
                flags=flags, threads=threads))
        if periodic:
            self._forward.append(pyfftw.FFTW(self.real, self.hat, axes=periodic, flags=flags,
                                             threads=threads))
            self._inverse.insert(0, pyfftw.FFTW(self.hat, self.real, axes=periodic,
                                                direction="FFTW_BACKWARD", flags=flags,
                                                threads=threads))
        self.real[...] = 0.0  # a measuring planner writes into the buffers
        self.hat[...] = 0.0

    def replan(self, saved: wisdom.Wisdom) -> bool:
        """Rebuild the plans from the wisdom ``saved`` alone (a checkpoint's), so that they are
        the plans that ``saved`` was planned with; the process's wisdom is left as it was.
        Where ``saved`` does not know these transforms (another thread count or FFTW build),
        they are planned afresh and False is returned."""
        with wisdom.alone(saved):
            try:
                self._plan("FFTW_WISDOM_ONLY")
                self.wisdom = saved
                return True
            except RuntimeError:  # "No FFTW wisdom is known for this plan."
                self._plan()
                self.wisdom = pyfftw.export_wisdom()
                return False

    def forward(self) -> np.ndarray:
        for plan in self._forward:
            plan.execute()
        return self.hat

    def inverse(self) -> np.ndarray:
        for plan in self._inverse:
            plan.execute()
        return self.real


class PoissonSolver:
    """Exact solver of the discrete Poisson equation on the grid: transforms along y and z and
    tridiagonal lines along x, or (``lines=False``) transforms along every axis. ``backend``
    "fftw" (planned pyFFTW transforms, the default when pyfftw is installed) or "scipy". It
    works in ``grid.dtype``."""

    def __init__(self, grid: Grid, lines: bool | None = None,
                 backend: Literal["fftw", "scipy"] | None = None) -> None:
        self.grid = grid
        self.dtype = np.dtype(grid.dtype)
        self.walled = np.array([not p for p in grid.periodic], dtype=np.int64)
        self.periodic_axes = tuple(a for a in range(3) if grid.periodic[a])
        self.wall_axes = tuple(a for a in range(3) if not grid.periodic[a])
        self.lines = grid.shape[0] > 2 and (lines is None or lines)
        self.line_block = LINE_BLOCK
        if self.lines:
            self._factor_lines()
        else:
            self._eigenvalues()
        self.backend = backend or ("fftw" if pyfftw is not None else "scipy")
        if self.backend == "fftw" and pyfftw is None:
            raise ImportError("backend 'fftw' needs pyfftw (pip install pyfftw)")
        self.plans: PlannedTransforms | None = None
        if self.backend == "fftw":
            threads = min(get_num_threads(), max(1, grid.n_cells // CELLS_PER_FFTW_THREAD))
            self.plans = PlannedTransforms(grid.shape, *self._axes(), threads, self.dtype)
            self.rhs = self.plans.real
        else:
            self.rhs = np.zeros(grid.shape, dtype=self.dtype)
        scale = self.plans.scale if self.plans is not None else 1.0
        self._h2 = self.dtype.type(grid.dx**2 * scale)
        self._scale = scale
        if not self.lines:
            self.eig = (self.eig / scale).astype(self.dtype)

    def state_arrays(self) -> dict[str, np.ndarray]:
        """For the checkpoint: the FFTW wisdom the plans were built with (none on scipy.fft)."""
        return {"wisdom": wisdom.encode(self.plans.wisdom)} if self.plans is not None else {}

    def load_state(self, state: Mapping[str, np.ndarray]) -> None:
        """Rebuild the plans from a checkpoint's wisdom when it is not theirs, so that the
        resumed run's transforms round off as the interrupted run's; a checkpoint without
        wisdom (a device run's, or on scipy.fft) leaves the plans as they are."""
        if self.plans is None or "wisdom" not in state:
            return
        saved = wisdom.decode(state["wisdom"])
        if saved != self.plans.wisdom and (saved is None or not self.plans.replan(saved)):
            warnings.warn("the checkpoint's FFTW wisdom does not give this run's transforms "
                          "(another thread count or FFTW?): they were planned afresh and the "
                          "resumed run may round off differently", stacklevel=2)

    def _axes(self) -> tuple[tuple[int, ...], tuple[int, ...]]:
        """(walled, periodic) axes the transforms run along."""
        if self.lines:
            return self.cross_walled, self.cross_periodic
        return self.wall_axes, self.periodic_axes

    def _eigenvalues(self) -> None:
        """The modified wavenumbers summed over the three axes, on the spectral grid."""
        grid = self.grid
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

    def _factor_lines(self) -> None:
        """Thomas factors (and the Sherman-Morrison vector z when x is periodic) per pair of
        y-z wavenumbers, on the spectral grid of the y-z transforms."""
        grid = self.grid
        n = grid.shape[0]
        dx2 = grid.dx**2
        self.cyclic = bool(grid.periodic[0])
        self.cross_walled = tuple(a for a in (1, 2) if not grid.periodic[a])
        self.cross_periodic = tuple(a for a in (1, 2) if grid.periodic[a])
        shape = list(grid.shape)
        if self.cross_periodic:
            shape[self.cross_periodic[-1]] = shape[self.cross_periodic[-1]] // 2 + 1
        lam = []
        for a in (1, 2):
            m = np.arange(shape[a])
            theta = (2.0 * np.pi if grid.periodic[a] else np.pi) * m / grid.shape[a]
            lam.append((2.0 * np.cos(theta) - 2.0) / dx2)
        mu = -dx2 * (lam[0][:, None] + lam[1][None, :])
        mu[0, 0] = 1.0  # the singular pair is solved apart; any regular value keeps this finite
        b = np.broadcast_to(-2.0 - mu, (n, *mu.shape)).copy()
        self.gamma = 2.0 + mu
        if self.cyclic:  # A' = A - u v^T with u = (gamma, 0, ..., 1), v = (1, 0, ..., 1 / gamma)
            b[0] -= self.gamma
            b[-1] -= 1.0 / self.gamma
        else:  # Neumann: phi_0 = phi_1, phi_{n+1} = phi_n
            b[0] += 1.0
            b[-1] += 1.0
        inv = np.empty_like(b)
        inv[0] = 1.0 / b[0]
        for i in range(1, n):
            inv[i] = 1.0 / (b[i] - inv[i - 1])
        z = np.zeros_like(b)
        fact = np.ones_like(mu)
        if self.cyclic:
            z[0] = self.gamma
            z[-1] = 1.0
            _solve_lines(z, inv, z, self.gamma, fact, 1.0, False, np.zeros_like(mu), LINE_BLOCK)
            fact = 1.0 / (1.0 + z[0] + z[-1] / self.gamma)
        # factored in float64, kept in the fields' type; z decays from both ends (by the root
        # r < 1 of r^2 - (2 + mu) r + 1 = 0 per cell), and its values below the smallest normal
        # number are set to 0, a change below round-off that spares the slow subnormal products
        # (in float32 beyond about 40 cells from the ends at large mu)
        z[np.abs(z) < np.finfo(self.dtype).tiny] = 0.0
        self.inv, self.z, self.fact, self.gamma = (a.astype(self.dtype)
                                                   for a in (inv, z, fact, self.gamma))
        self._s = np.zeros(mu.shape, dtype=_complex(self.dtype) if self.cross_periodic
                           else self.dtype)
        theta = (2.0 * np.pi if self.cyclic else np.pi) * np.arange(n) / n
        self.eig_x = (2.0 * np.cos(theta) - 2.0) / dx2

    def _x_line(self, line: np.ndarray) -> np.ndarray:
        """The pair (0, 0): lap_x phi = line along x (periodic or Neumann), mean zero."""
        if not self.cyclic and np.iscomplexobj(line):
            return self._x_line(line.real) + 1j * self._x_line(line.imag)
        hat = np.fft.fft(line) if self.cyclic else sfft.dct(line, type=2)
        hat[1:] /= self.eig_x[1:]
        hat[0] = 0.0
        out = np.fft.ifft(hat) if self.cyclic else sfft.idct(hat, type=2)
        return out if np.iscomplexobj(line) else out.real

    def _spectral_shape(self) -> tuple[int, int, int]:
        shape = list(self.grid.shape)
        if self.periodic_axes:
            last = self.periodic_axes[-1]
            shape[last] = shape[last] // 2 + 1
        return tuple(shape)  # type: ignore[return-value]

    def _forward(self, hat: np.ndarray, walled: tuple[int, ...], periodic: tuple[int, ...],
                 workers: int, overwrite: bool) -> np.ndarray:
        """DCT-II along the walled axes, then a real FFT along the periodic ones."""
        if walled:
            hat = sfft.dctn(hat, type=2, axes=walled, workers=workers, overwrite_x=overwrite)
        if periodic:
            hat = sfft.rfftn(hat, axes=periodic, workers=workers)
        return hat

    def _inverse(self, hat: np.ndarray, walled: tuple[int, ...], periodic: tuple[int, ...],
                 workers: int) -> np.ndarray:
        """The inverse of ``_forward``, in place where the transforms allow."""
        if periodic:
            hat = sfft.irfftn(hat, s=[self.grid.shape[a] for a in periodic], axes=periodic,
                              workers=workers)
        if walled:
            hat = sfft.idctn(hat, type=2, axes=walled, workers=workers, overwrite_x=True)
        return hat

    def solve(self, rhs: np.ndarray, overwrite: bool = False) -> np.ndarray:
        """Return phi (unpadded) with lap phi = rhs; the mean of phi is zero. With
        ``overwrite`` the transforms may work in rhs's memory and phi may be the solver's own
        buffer (valid until the next solve): no arrays of grid size are allocated along the
        way; rhs = ``self.rhs`` spares the copy into the planned buffer."""
        walled, periodic = self._axes()
        workers = get_num_threads()
        if self.plans is not None:
            if rhs is not self.plans.real:
                np.copyto(self.plans.real, rhs)
            hat = self.plans.forward()
        else:
            hat = self._forward(rhs, walled, periodic, workers, overwrite)
        if self.lines:
            line = self._x_line(hat[:, 0, 0].astype(np.result_type(hat.dtype, np.float64))
                                * self._scale)
            _solve_lines(hat, self.inv, self.z, self.gamma, self.fact, self._h2, self.cyclic,
                         self._s, self.line_block)
            hat[:, 0, 0] = line
        else:
            hat = np.ascontiguousarray(hat)
            _divide(hat, self.eig)
        if self.plans is not None:
            phi = self.plans.inverse()
            return phi if overwrite else phi.copy()
        return self._inverse(hat, walled, periodic, workers)

    def project(self, u: np.ndarray, v: np.ndarray, w: np.ndarray, p: np.ndarray,
                zeta_dt: float) -> None:
        """Make (u, v, w) discretely divergence-free, (9)-(11). The ghosts of u, v, w must be
        filled on entry (the divergence reads them); those of u, v, w and p are on exit. The
        divergence is written into the transforms' own buffer, the correction reads phi where
        the inverse transform left it and fills the ghosts in its pass."""
        divergence(u, v, w, self.grid.dx, 1.0 / zeta_dt, self.rhs)
        phi = self.solve(self.rhs, overwrite=True)
        correct(u, v, w, p, np.ascontiguousarray(phi), self.walled, self.grid.dx, zeta_dt)
