"""Uhlmann's immersed boundary method for rigid spheres (method.md section 5), as array kernels.

All kernels are pure functions of arrays. Fields are padded float64 arrays of shape
(nx + 2, ny + 2, nz + 2) (docs/conventions.md); ``origin[c, a]`` is the position, in cells, of
padded index 0 of velocity component c along axis a (``Grid.offsets(c)``: 0 along c, -1/2
across), so that point (i, j, k) of component c sits at ((i + origin[c, 0]) dx, ...).
``periodic`` is an int8 array of three flags. Along a periodic axis the stencil indices wrap into
the interior 1..n, so a sphere across the boundary sees its periodic images; along a wall axis
interpolation may read the ghost layer (index 0 and n + 1, filled by the boundary conditions) and
spreading writes only to the fluid points of the interior (1..n, 1..n-1 for the wall-normal
component, whose index n is the wall face). ``refresh_ghosts`` then updates the ghost images of
the boundary points written, so the fields leave with valid ghosts without a full refill. The
reaction on a sphere counts only the share of each marker's force that reaches fluid points which
keep it (``kept_shares``, ``marker_moments``): the weights dropped at a box wall, and in a pipe
those on points inside the pipe wall (reset by the next wall forcing), are left out on both sides.

The regularized delta function is the 3-point kernel of Roma, Peskin & Berger (1999):

    phi(r) = (1 + sqrt(1 - 3 r^2)) / 3                      |r| <= 1/2
           = (5 - 3 |r| - sqrt(1 - 3 (1 - |r|)^2)) / 6      1/2 <= |r| <= 3/2
           = 0                                              otherwise
    delta_h(x) = phi(x/dx) phi(y/dx) phi(z/dx) / dx^3

Spreading is a scatter; it is made race-free by colouring the markers: the axis with the most cells
is cut into slabs of at least three cells, markers are sorted into slabs by their cell, and the even
slabs are spread in parallel, then the odd ones. A marker in a slab writes at most one plane beyond
either side of its slab, so two slabs of the same parity never write the same point (an even number
of slabs keeps this true across a periodic boundary).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit, prange
from numpy.typing import NDArray

from pipebed.engine.grid import Grid
from pipebed.engine.markers import (
    DEFAULT_RETRACTION,
    marker_count,
    marker_volume,
    retracted_radius,
    saff_kuijlaars,
)

SLAB_WIDTH = 4
"""Cells per colouring slab (at least 3 for the 3-point kernel)."""


@njit(inline="always", cache=True)
def _roma(r: float) -> float:
    a = abs(r)
    if a <= 0.5:
        return (1.0 + math.sqrt(max(0.0, 1.0 - 3.0 * a * a))) / 3.0
    if a <= 1.5:
        b = 1.0 - a
        return (5.0 - 3.0 * a - math.sqrt(max(0.0, 1.0 - 3.0 * b * b))) / 6.0
    return 0.0


@njit(cache=True)
def roma_delta(r: NDArray[np.float64], out: NDArray[np.float64]) -> None:
    """One-dimensional kernel phi(r) of Roma et al. (1999), r in grid spacings (see module)."""
    for i in range(r.size):
        out[i] = _roma(r[i])


@njit(inline="always", cache=True)
def _axis(x: float, dx: float, org: float, n: int, periodic: int, lo: int,
          hi: int) -> tuple[int, int, int, float, float, float]:
    """Indices and weights of the 3-point kernel along one axis about the point nearest to x.

    Periodic: the indices wrap into 1..n. Otherwise an index outside lo..hi gets weight 0 and is
    clamped to the nearest index inside (so that it stays next to the marker).
    """
    s = x / dx - org
    c = int(math.floor(s + 0.5))
    w0, w1, w2 = _roma(s - c + 1.0), _roma(s - c), _roma(s - c - 1.0)
    i0, i1, i2 = c - 1, c, c + 1
    if periodic:
        i0, i1, i2 = (i0 - 1) % n + 1, (i1 - 1) % n + 1, (i2 - 1) % n + 1
    else:
        if i0 < lo or i0 > hi:
            i0, w0 = min(max(i0, lo), hi), 0.0
        if i1 < lo or i1 > hi:
            i1, w1 = min(max(i1, lo), hi), 0.0
        if i2 < lo or i2 > hi:
            i2, w2 = min(max(i2, lo), hi), 0.0
    return i0, i1, i2, w0, w1, w2


@njit(inline="always", cache=True)
def _plane(f: NDArray[np.float64], i: int, j0: int, j1: int, j2: int, k0: int, k1: int, k2: int,
           b0: float, b1: float, b2: float, c0: float, c1: float, c2: float) -> float:
    return (b0 * (c0 * f[i, j0, k0] + c1 * f[i, j0, k1] + c2 * f[i, j0, k2])
            + b1 * (c0 * f[i, j1, k0] + c1 * f[i, j1, k1] + c2 * f[i, j1, k2])
            + b2 * (c0 * f[i, j2, k0] + c1 * f[i, j2, k1] + c2 * f[i, j2, k2]))


@njit(inline="always", cache=True)
def _interp_one(f: NDArray[np.float64], x: float, y: float, z: float, org: NDArray[np.float64],
                dx: float, periodic: NDArray[np.int8]) -> float:
    nx, ny, nz = f.shape[0] - 2, f.shape[1] - 2, f.shape[2] - 2
    i0, i1, i2, a0, a1, a2 = _axis(x, dx, org[0], nx, periodic[0], 0, nx + 1)
    j0, j1, j2, b0, b1, b2 = _axis(y, dx, org[1], ny, periodic[1], 0, ny + 1)
    k0, k1, k2, c0, c1, c2 = _axis(z, dx, org[2], nz, periodic[2], 0, nz + 1)
    return (a0 * _plane(f, i0, j0, j1, j2, k0, k1, k2, b0, b1, b2, c0, c1, c2)
            + a1 * _plane(f, i1, j0, j1, j2, k0, k1, k2, b0, b1, b2, c0, c1, c2)
            + a2 * _plane(f, i2, j0, j1, j2, k0, k1, k2, b0, b1, b2, c0, c1, c2))


@njit(parallel=True, cache=True)
def interpolate(u: NDArray[np.float64], v: NDArray[np.float64], w: NDArray[np.float64],
                X: NDArray[np.float64], dx: float, origin: NDArray[np.float64],
                periodic: NDArray[np.int8], out: NDArray[np.float64]) -> None:
    """Velocity at the markers, out[ml, c] = U_c(X_l) (section 5, first step):

        U_c(X_l) = sum_ijk u_c[ijk] delta_h(x_c[ijk] - X_l) dx^3
    """
    for ml in prange(X.shape[0]):
        out[ml, 0] = _interp_one(u, X[ml, 0], X[ml, 1], X[ml, 2], origin[0], dx, periodic)
        out[ml, 1] = _interp_one(v, X[ml, 0], X[ml, 1], X[ml, 2], origin[1], dx, periodic)
        out[ml, 2] = _interp_one(w, X[ml, 0], X[ml, 1], X[ml, 2], origin[2], dx, periodic)


@njit(inline="always", cache=True)
def _add_plane(f: NDArray[np.float64], i: int, j0: int, j1: int, j2: int, k0: int, k1: int,
               k2: int, a: float, b0: float, b1: float, b2: float, c0: float, c1: float,
               c2: float) -> None:
    ab = a * b0
    f[i, j0, k0] += ab * c0
    f[i, j0, k1] += ab * c1
    f[i, j0, k2] += ab * c2
    ab = a * b1
    f[i, j1, k0] += ab * c0
    f[i, j1, k1] += ab * c1
    f[i, j1, k2] += ab * c2
    ab = a * b2
    f[i, j2, k0] += ab * c0
    f[i, j2, k1] += ab * c1
    f[i, j2, k2] += ab * c2


@njit(inline="always", cache=True)
def _last(n: int, org: float, periodic: int) -> int:
    """Last interior index that holds fluid: n, except for the wall-normal component along a
    wall axis, whose index n is the wall face (held at zero)."""
    if not periodic and org == 0.0:
        return n - 1
    return n


@njit(inline="always", cache=True)
def _spread_one(f: NDArray[np.float64], x: float, y: float, z: float, value: float,
                org: NDArray[np.float64], dx: float, periodic: NDArray[np.int8]) -> None:
    nx, ny, nz = f.shape[0] - 2, f.shape[1] - 2, f.shape[2] - 2
    hx, hy, hz = (_last(nx, org[0], periodic[0]), _last(ny, org[1], periodic[1]),
                  _last(nz, org[2], periodic[2]))
    i0, i1, i2, a0, a1, a2 = _axis(x, dx, org[0], nx, periodic[0], 1, hx)
    j0, j1, j2, b0, b1, b2 = _axis(y, dx, org[1], ny, periodic[1], 1, hy)
    k0, k1, k2, c0, c1, c2 = _axis(z, dx, org[2], nz, periodic[2], 1, hz)
    _add_plane(f, i0, j0, j1, j2, k0, k1, k2, value * a0, b0, b1, b2, c0, c1, c2)
    _add_plane(f, i1, j0, j1, j2, k0, k1, k2, value * a1, b0, b1, b2, c0, c1, c2)
    _add_plane(f, i2, j0, j1, j2, k0, k1, k2, value * a2, b0, b1, b2, c0, c1, c2)


@njit(parallel=True, cache=True)
def spread(u: NDArray[np.float64], v: NDArray[np.float64], w: NDArray[np.float64],
           X: NDArray[np.float64], F: NDArray[np.float64], dV: NDArray[np.float64],
           scale: float, dx: float, origin: NDArray[np.float64], periodic: NDArray[np.int8],
           order: NDArray[np.int64], slab_start: NDArray[np.int64]) -> None:
    """Add scale * f to the fields, f the marker forces spread with the same kernel (8):

        f_c[ijk] = sum_l F_lc delta_h(x_c[ijk] - X_l) dV_l

    (scale = zeta_k dt gives u*** = u** + zeta_k dt f). ``order`` lists the markers slab by slab,
    slab s holding order[slab_start[s]:slab_start[s + 1]] (``sort_into_slabs``); even slabs run
    in parallel, then odd ones, so no two threads write the same point.
    """
    n_slabs = slab_start.size - 1
    inv_vol = 1.0 / (dx * dx * dx)
    for parity in range(2):
        for t in prange((n_slabs - parity + 1) // 2):
            s = 2 * t + parity
            for q in range(slab_start[s], slab_start[s + 1]):
                ml = order[q]
                c = scale * dV[ml] * inv_vol
                x, y, z = X[ml, 0], X[ml, 1], X[ml, 2]
                _spread_one(u, x, y, z, c * F[ml, 0], origin[0], dx, periodic)
                _spread_one(v, x, y, z, c * F[ml, 1], origin[1], dx, periodic)
                _spread_one(w, x, y, z, c * F[ml, 2], origin[2], dx, periodic)


@njit(inline="always", cache=True)
def _image(i: int, n: int, org: float, periodic: int) -> tuple[int, float]:
    """Ghost image of interior index i along one axis and its sign, (-1, 0) if none:
    periodic a[0] = a[n], a[n+1] = a[1]; wall, tangential a[0] = -a[1], a[n+1] = -a[n];
    wall-normal component: no image (its wall faces and ghosts stay zero)."""
    if periodic:
        if i == 1:
            return n + 1, 1.0
        if i == n:
            return 0, 1.0
        return -1, 0.0
    if org == 0.0:
        return -1, 0.0
    if i == 1:
        return 0, -1.0
    if i == n:
        return n + 1, -1.0
    return -1, 0.0


@njit(inline="always", cache=True)
def _refresh_point(f: NDArray[np.float64], i: int, j: int, k: int, org: NDArray[np.float64],
                   periodic: NDArray[np.int8]) -> None:
    nx, ny, nz = f.shape[0] - 2, f.shape[1] - 2, f.shape[2] - 2
    gi, si = _image(i, nx, org[0], periodic[0])
    gj, sj = _image(j, ny, org[1], periodic[1])
    gk, sk = _image(k, nz, org[2], periodic[2])
    value = f[i, j, k]
    if gi >= 0:
        f[gi, j, k] = si * value
        if gj >= 0:
            f[gi, gj, k] = si * sj * value
            if gk >= 0:
                f[gi, gj, gk] = si * sj * sk * value
        if gk >= 0:
            f[gi, j, gk] = si * sk * value
    if gj >= 0:
        f[i, gj, k] = sj * value
        if gk >= 0:
            f[i, gj, gk] = sj * sk * value
    if gk >= 0:
        f[i, j, gk] = sk * value


@njit(cache=True)
def refresh_ghosts(f: NDArray[np.float64], X: NDArray[np.float64], dx: float,
                   org: NDArray[np.float64], periodic: NDArray[np.int8]) -> None:
    """After ``spread``: the ghost images (docs/conventions.md) of the boundary points that the
    markers wrote, so that ghosts valid before spreading are valid after it, as if the whole
    ghost layer had been refilled (``boundary.fill_ghosts``), at the cost of the few markers near
    a boundary. Serial: only markers whose stencil reaches a boundary plane do any work."""
    nx, ny, nz = f.shape[0] - 2, f.shape[1] - 2, f.shape[2] - 2
    for ml in range(X.shape[0]):
        i0, i1, i2, _, _, _ = _axis(X[ml, 0], dx, org[0], nx, periodic[0], 1, nx)
        j0, j1, j2, _, _, _ = _axis(X[ml, 1], dx, org[1], ny, periodic[1], 1, ny)
        k0, k1, k2, _, _, _ = _axis(X[ml, 2], dx, org[2], nz, periodic[2], 1, nz)
        near = (min(i0, i1, i2) == 1 or max(i0, i1, i2) == nx or min(j0, j1, j2) == 1
                or max(j0, j1, j2) == ny or min(k0, k1, k2) == 1 or max(k0, k1, k2) == nz)
        if not near:
            continue
        for i in (i0, i1, i2):
            for j in (j0, j1, j2):
                for k in (k0, k1, k2):
                    _refresh_point(f, i, j, k, org, periodic)


def slab_layout(shape: tuple[int, int, int], periodic: tuple[bool, bool, bool]) -> tuple[int, int]:
    """Colouring axis (the one with most cells) and slab count (even along a periodic axis)."""
    axis = int(np.argmax(shape))
    n = shape[axis]
    n_slabs = 2 * (n // (2 * SLAB_WIDTH)) if periodic[axis] else n // SLAB_WIDTH
    return axis, max(1, n_slabs)


@njit(cache=True)
def sort_into_slabs(X: NDArray[np.float64], axis: int, dx: float, n: int, periodic: int,
                    n_slabs: int, order: NDArray[np.int64], slab_start: NDArray[np.int64]) -> None:
    """Counting sort of the markers by slab, slab s = min(cell // SLAB_WIDTH, n_slabs - 1) with
    cell = floor(X_axis / dx) (wrapped into 0..n-1 along a periodic axis, clipped otherwise)."""
    m = X.shape[0]
    slab_start[:] = 0
    for ml in range(m):
        s = _slab(X[ml, axis], dx, n, periodic, n_slabs)
        slab_start[s + 1] += 1
    for s in range(n_slabs):
        slab_start[s + 1] += slab_start[s]
    fill = slab_start[:-1].copy()
    for ml in range(m):
        s = _slab(X[ml, axis], dx, n, periodic, n_slabs)
        order[fill[s]] = ml
        fill[s] += 1


@njit(inline="always", cache=True)
def _slab(x: float, dx: float, n: int, periodic: int, n_slabs: int) -> int:
    c = int(math.floor(x / dx))
    c = c % n if periodic else min(max(c, 0), n - 1)
    return min(c // SLAB_WIDTH, n_slabs - 1)


@njit(parallel=True, cache=True)
def place_markers(centre: NDArray[np.float64], owner: NDArray[np.int64],
                  offset: NDArray[np.float64], X: NDArray[np.float64]) -> None:
    """Marker positions X_l = x_c(owner_l) + R_r e_l (e_l the unit points of (15), (16))."""
    for ml in prange(X.shape[0]):
        p = owner[ml]
        for a in range(3):
            X[ml, a] = centre[p, a] + offset[ml, a]


@njit(parallel=True, cache=True)
def marker_forces(U: NDArray[np.float64], U_from: NDArray[np.float64], relax: float,
                  offset: NDArray[np.float64], owner: NDArray[np.int64],
                  velocity: NDArray[np.float64], omega: NDArray[np.float64], inv_zdt: float,
                  F: NDArray[np.float64], F_total: NDArray[np.float64]) -> None:
    """Marker force (13), (14), accumulated over multi-direct forcing iterations:

        U_d = u_c + w_c x (X_l - x_c)                                             (13)
        U_t = U_d  (relax = 1),  else  U_from + relax (U_d - U_from)
        F_l = (U_t - U(X_l)) / (zeta_k dt),   F_total += F_l                     (14)

    ``offset`` is X_l - x_c; ``U_from`` the fluid velocity at the markers when the stage began
    (read only when relax != 1), so the slip carried into the stage is relaxed by ``relax``.
    """
    for ml in prange(U.shape[0]):
        p = owner[ml]
        rx, ry, rz = offset[ml, 0], offset[ml, 1], offset[ml, 2]
        ud0 = velocity[p, 0] + omega[p, 1] * rz - omega[p, 2] * ry
        ud1 = velocity[p, 1] + omega[p, 2] * rx - omega[p, 0] * rz
        ud2 = velocity[p, 2] + omega[p, 0] * ry - omega[p, 1] * rx
        if relax != 1.0:
            ud0 = U_from[ml, 0] + relax * (ud0 - U_from[ml, 0])
            ud1 = U_from[ml, 1] + relax * (ud1 - U_from[ml, 1])
            ud2 = U_from[ml, 2] + relax * (ud2 - U_from[ml, 2])
        F[ml, 0] = (ud0 - U[ml, 0]) * inv_zdt
        F[ml, 1] = (ud1 - U[ml, 1]) * inv_zdt
        F[ml, 2] = (ud2 - U[ml, 2]) * inv_zdt
        F_total[ml, 0] += F[ml, 0]
        F_total[ml, 1] += F[ml, 1]
        F_total[ml, 2] += F[ml, 2]


@njit(inline="always", cache=True)
def _axis_share(x: float, dx: float, org: float, n: int, periodic: int,
                hi: int) -> tuple[float, float]:
    """Along one axis, the sum of the weights that ``spread`` keeps (``_axis(..., 1, hi)``) and
    their first moment sum_d w_d (x_d - x): exactly (1, 0) along a periodic axis, where nothing is
    dropped and the kernel's moment conditions hold."""
    if periodic:
        return 1.0, 0.0
    s = x / dx - org
    c = math.floor(s + 0.5)
    _, _, _, w0, w1, w2 = _axis(x, dx, org, n, periodic, 1, hi)
    return w0 + w1 + w2, ((c - 1.0 - s) * w0 + (c - s) * w1 + (c + 1.0 - s) * w2) * dx


@njit(inline="always", cache=True)
def _mask_share(solid: NDArray[np.bool_], y: float, z: float, dx: float, org: NDArray[np.float64],
                n1: int, n2: int, periodic: NDArray[np.int8], h1: int,
                h2: int) -> tuple[float, float, float, bool]:
    """Cross-section (y, z) share of one component's stencil on the points not ``solid``:
    (S, S_y, S_z) = sum_jk b_j c_k (1, y_j - y, z_k - z) over kept points, and whether any
    weighted point of the stencil is solid (if not, the caller keeps the exact product form)."""
    j0, j1, j2, b0, b1, b2 = _axis(y, dx, org[1], n1, periodic[1], 1, h1)
    k0, k1, k2, c0, c1, c2 = _axis(z, dx, org[2], n2, periodic[2], 1, h2)
    if not (solid[j0, k0] or solid[j0, k1] or solid[j0, k2] or solid[j1, k0] or solid[j1, k1]
            or solid[j1, k2] or solid[j2, k0] or solid[j2, k1] or solid[j2, k2]):
        return 1.0, 0.0, 0.0, False
    sy, sz = y / dx - org[1], z / dx - org[2]
    cy, cz = math.floor(sy + 0.5), math.floor(sz + 0.5)
    ry0, ry1, ry2 = (cy - 1.0 - sy) * dx, (cy - sy) * dx, (cy + 1.0 - sy) * dx
    rz0, rz1, rz2 = (cz - 1.0 - sz) * dx, (cz - sz) * dx, (cz + 1.0 - sz) * dx
    S = Sy = Sz = 0.0
    for dj in range(3):
        j, b, ry = (j0, b0, ry0) if dj == 0 else ((j1, b1, ry1) if dj == 1 else (j2, b2, ry2))
        row = rowz = 0.0
        if not solid[j, k0]:
            row += c0
            rowz += c0 * rz0
        if not solid[j, k1]:
            row += c1
            rowz += c1 * rz1
        if not solid[j, k2]:
            row += c2
            rowz += c2 * rz2
        S += b * row
        Sy += b * ry * row
        Sz += b * rowz
    return S, Sy, Sz, True


@njit(parallel=True, cache=True)
def kept_shares(X: NDArray[np.float64], dx: float, shape: NDArray[np.int64],
                origin: NDArray[np.float64], periodic: NDArray[np.int8],
                solid: NDArray[np.bool_], near: NDArray[np.bool_], use_solid: int,
                kept: NDArray[np.float64], kept_moment: NDArray[np.float64]) -> None:
    """Share of each marker's force that ``spread`` gives to fluid points that keep it, per
    component c: kept[ml, c] = sum_ijk w_ijk over the kept points of the stencil of X_l (w_ijk
    = delta_h(x_c[ijk] - X_l) dx^3, the weights of ``spread``), and its first moment
    kept_moment[ml, c, a] = sum_ijk w_ijk (x_c[ijk] - X_l)_a (positions unwrapped across a periodic
    boundary). Kept: the points ``spread`` writes (interior, not the wall face of the
    wall-normal component of a walled axis) that are not ``solid[c]`` ((ny + 2, nz + 2) padded
    cross-section mask, x-invariant, used when ``use_solid``: the points inside a pipe wall, whose
    forcing the next wall forcing erases; ``near``, (ny + 2, nz + 2): True where a solid point of
    any component lies within two indices in j and k, wrapped, looked up at the marker's cell, so
    that the markers far from the wall skip the mask). So the
    fluid receives the momentum F_lc dV_l kept[ml, c] and, about a point x_c, the angular
    momentum ((X_l - x_c) kept[ml, c] + kept_moment[ml, c]) x e_c F_lc dV_l: ``marker_moments``
    uses these for the reaction. Where nothing is dropped (periodic axes, fully fluid stencil),
    kept = 1 and kept_moment = 0 exactly. ``shape`` = (nx, ny, nz)."""
    nx, ny, nz = shape[0], shape[1], shape[2]
    for ml in prange(X.shape[0]):
        x, y, z = X[ml, 0], X[ml, 1], X[ml, 2]
        check = False
        if use_solid:
            # the marker's cell; every stencil point of every component is within 2 indices
            jp, kp = int(math.floor(y / dx)) + 1, int(math.floor(z / dx)) + 1
            jp = (jp - 1) % ny + 1 if periodic[1] else min(max(jp, 1), ny)
            kp = (kp - 1) % nz + 1 if periodic[2] else min(max(kp, 1), nz)
            check = near[jp, kp]
        for c in range(3):
            org = origin[c]
            hx, hy, hz = (_last(nx, org[0], periodic[0]), _last(ny, org[1], periodic[1]),
                          _last(nz, org[2], periodic[2]))
            A, A1 = _axis_share(x, dx, org[0], nx, periodic[0], hx)
            B, B1 = _axis_share(y, dx, org[1], ny, periodic[1], hy)
            C, C1 = _axis_share(z, dx, org[2], nz, periodic[2], hz)
            S, Sy, Sz = B * C, B1 * C, B * C1
            if check:
                mS, mSy, mSz, hit = _mask_share(solid[c], y, z, dx, org, ny, nz, periodic, hy, hz)
                if hit:
                    S, Sy, Sz = mS, mSy, mSz
            kept[ml, c] = A * S
            kept_moment[ml, c, 0] = A1 * S
            kept_moment[ml, c, 1] = A * Sy
            kept_moment[ml, c, 2] = A * Sz


@njit(parallel=True, cache=True)
def marker_moments(F: NDArray[np.float64], dV: NDArray[np.float64],
                   offset: NDArray[np.float64], first: NDArray[np.int64],
                   kept: NDArray[np.float64], kept_moment: NDArray[np.float64],
                   force: NDArray[np.float64], torque: NDArray[np.float64]) -> None:
    """IBM integrals per particle p, markers first[p]..first[p+1]-1, of the forcing the fluid
    actually receives (``kept_shares``: kappa_lc = kept[l, c], m_lc = kept_moment[l, c]):

        INT f dV             = sum_l sum_c e_c F_lc dV_l kappa_lc                       (30)
        INT (x - x_c) x f dV = sum_l sum_c ((X_l - x_c) kappa_lc + m_lc) x e_c F_lc dV_l  (31)

    With kappa = 1, m = 0 (no stencil point dropped) these are sum_l F_l dV_l and
    sum_l (X_l - x_c) x F_l dV_l. Near a box wall or a pipe wall part of the kernel of a marker
    falls on points that do not keep the forcing; counting it would load the particle with a
    reaction that no fluid momentum balances (a spurious drag near walls that grows as dt shrinks,
    since the markers ask for the same velocity again every stage).
    """
    for p in prange(first.size - 1):
        f0 = f1 = f2 = t0 = t1 = t2 = 0.0
        for ml in range(first[p], first[p + 1]):
            g0 = F[ml, 0] * dV[ml] * kept[ml, 0]
            g1 = F[ml, 1] * dV[ml] * kept[ml, 1]
            g2 = F[ml, 2] * dV[ml] * kept[ml, 2]
            rx, ry, rz = offset[ml, 0], offset[ml, 1], offset[ml, 2]
            f0 += g0
            f1 += g1
            f2 += g2
            # lever arm of component c: (X_l - x_c) + m_lc / kappa_lc, times kappa_lc F_lc dV_l
            q0, q1, q2 = F[ml, 0] * dV[ml], F[ml, 1] * dV[ml], F[ml, 2] * dV[ml]
            t0 += ry * g2 + kept_moment[ml, 2, 1] * q2 - rz * g1 - kept_moment[ml, 1, 2] * q1
            t1 += rz * g0 + kept_moment[ml, 0, 2] * q0 - rx * g2 - kept_moment[ml, 2, 0] * q2
            t2 += rx * g1 + kept_moment[ml, 1, 0] * q1 - ry * g0 - kept_moment[ml, 0, 1] * q0
        force[p, 0], force[p, 1], force[p, 2] = f0, f1, f2
        torque[p, 0], torque[p, 1], torque[p, 2] = t0, t1, t2


@njit(inline="always", cache=True)
def _fraction(px: float, py: float, pz: float, R: float, h: float) -> float:
    """Volume fraction of the cube of half-side h centred at (px, py, pz) (relative to the
    sphere centre) inside the sphere of radius R: level-set approximation of Kempe & Frohlich
    (2012), alpha = sum_m max(-phi_m, 0) / sum_m |phi_m| over the 8 corners, phi = |x| - R."""
    d2 = px * px + py * py + pz * pz
    band = R + 0.8660254037844387 * 2.0 * h
    if d2 >= band * band:
        return 0.0
    inner = R - 0.8660254037844387 * 2.0 * h
    if inner > 0.0 and d2 <= inner * inner:
        return 1.0
    neg = 0.0
    tot = 0.0
    for sx in (-h, h):
        for sy in (-h, h):
            for sz in (-h, h):
                x, y, z = px + sx, py + sy, pz + sz
                phi = math.sqrt(x * x + y * y + z * z) - R
                tot += abs(phi)
                if phi < 0.0:
                    neg -= phi
    if tot == 0.0:
        return 0.0
    return neg / tot


@njit(inline="always", cache=True)
def _range(xc: float, R: float, dx: float, org: float, n: int, periodic: int) -> tuple[int, int]:
    lo = int(math.floor((xc - R) / dx - org)) - 1
    hi = int(math.ceil((xc + R) / dx - org)) + 1
    if not periodic:
        lo = max(lo, 1)
        hi = min(hi, n)
    return lo, hi


@njit(parallel=True, cache=True)
def internal_integrals(u: NDArray[np.float64], v: NDArray[np.float64], w: NDArray[np.float64],
                       centre: NDArray[np.float64], radius: NDArray[np.float64], dx: float,
                       origin: NDArray[np.float64], periodic: NDArray[np.int8],
                       momentum: NDArray[np.float64], angular: NDArray[np.float64]) -> None:
    """Fluid momentum and angular momentum (per unit density) inside each sphere:

        INT u dV             = sum_ijk u_ijk dx^3 alpha_ijk                      (32)
        INT (x - x_c) x u dV = sum_ijk (x_ijk - x_c) x u_ijk dx^3 alpha_ijk      (33)

    each component on its own staggered points, alpha_ijk the fraction of that component's cell
    (the cube of side dx centred on the point) inside the sphere (``_fraction``). Along periodic
    axes the indices wrap (x_ijk then stays the unwrapped image next to the sphere); along wall
    axes only interior points 1..n count. On each grid line along z the points whose cell lies
    wholly inside (|x - x_c| <= R - sqrt(3) dx / 2, alpha = 1) are a run: there the sums take
    sum u and sum k u (z - z_c = (k + org_z) dx - z_c) without evaluating alpha.
    """
    h = 0.5 * dx
    vol = dx * dx * dx
    for p in prange(centre.shape[0]):
        R = radius[p]
        m0 = m1 = m2 = a0 = a1 = a2 = 0.0
        for c in range(3):
            f = u if c == 0 else (v if c == 1 else w)
            nx, ny, nz = f.shape[0] - 2, f.shape[1] - 2, f.shape[2] - 2
            org = origin[c]
            ilo, ihi = _range(centre[p, 0], R, dx, org[0], nx, periodic[0])
            jlo, jhi = _range(centre[p, 1], R, dx, org[1], ny, periodic[1])
            klo, khi = _range(centre[p, 2], R, dx, org[2], nz, periodic[2])
            band2 = (R + 0.8660254037844387 * dx) ** 2
            inner2 = max(R - 0.8660254037844387 * dx, 0.0) ** 2
            s0 = sx = sy = sz = 0.0
            for i in range(ilo, ihi + 1):
                rx = (i + org[0]) * dx - centre[p, 0]
                iw = (i - 1) % nx + 1
                for j in range(jlo, jhi + 1):
                    ry = (j + org[1]) * dx - centre[p, 1]
                    r2 = rx * rx + ry * ry
                    if r2 >= band2:
                        continue
                    jw = (j - 1) % ny + 1
                    half = math.sqrt(band2 - r2)
                    k0 = max(klo, int(math.ceil((centre[p, 2] - half) / dx - org[2])))
                    k1 = min(khi, int(math.floor((centre[p, 2] + half) / dx - org[2])))
                    ka, kb = k1 + 1, k1  # the run of whole cells, empty unless the row has one
                    if r2 < inner2:
                        run = math.sqrt(inner2 - r2)
                        ka = max(k0, int(math.ceil((centre[p, 2] - run) / dx - org[2])))
                        kb = min(k1, int(math.floor((centre[p, 2] + run) / dx - org[2])))
                        if ka > kb:
                            ka, kb = k1 + 1, k1
                    t0 = tk = 0.0
                    for k in range(ka, kb + 1):
                        kw = k
                        if kw < 1:
                            kw += nz
                        elif kw > nz:
                            kw -= nz
                        q = f[iw, jw, kw]
                        t0 += q
                        tk += k * q
                    s0 += t0
                    sx += rx * t0
                    sy += ry * t0
                    sz += dx * tk + (org[2] * dx - centre[p, 2]) * t0
                    for kk in range(k0, k1 + 1 - (kb + 1 - ka)):  # the cells cut by the surface
                        k = kk if kk < ka else kk + (kb + 1 - ka)
                        rz = (k + org[2]) * dx - centre[p, 2]
                        alpha = _fraction(rx, ry, rz, R, h)
                        if alpha == 0.0:
                            continue
                        kw = k
                        if kw < 1:
                            kw += nz
                        elif kw > nz:
                            kw -= nz
                        q = f[iw, jw, kw] * alpha
                        s0 += q
                        sx += rx * q
                        sy += ry * q
                        sz += rz * q
            if c == 0:
                m0 += s0 * vol
                a1 += sz * vol
                a2 -= sy * vol
            elif c == 1:
                m1 += s0 * vol
                a2 += sx * vol
                a0 -= sz * vol
            else:
                m2 += s0 * vol
                a0 += sy * vol
                a1 -= sx * vol
        momentum[p, 0], momentum[p, 1], momentum[p, 2] = m0, m1, m2
        angular[p, 0], angular[p, 1], angular[p, 2] = a0, a1, a2


@dataclass
class ContactSetup:
    """What ``engine.contacts.advance`` needs besides the particles and the fluid increments:
    the contact history ``state``, the bounding ``geometry`` (engine.rigid.Geometry), the contact
    ``params`` (engine.rigid.ContactParams) and the number of sub-steps per stage ``n_sub``."""

    state: Any
    geometry: Any
    params: Any
    n_sub: int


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


class ParticleModel:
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

    ``stage`` keeps the ghost layers of u, v, w valid (``refresh_ghosts``; the divergence of (9)
    reads them). ``contacts`` (a ``ContactSetup``) hands the stage to ``engine.contacts.advance``.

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

    def __init__(self, grid: Grid, particles: Any, *, rho_f: float, nu: float,
                 gravity: Sequence[float], n_markers: int | Sequence[int] | None = None,
                 retraction: float = DEFAULT_RETRACTION, forcing_iterations: int = 1,
                 contacts: Any = None,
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
        self._F = np.empty((m, 3))
        self.marker_force = np.zeros((m, 3))
        self._kept = np.ones((m, 3))
        self._kept_moment = np.zeros((m, 3, 3))
        self._shape = np.array(grid.shape, dtype=np.int64)
        if solid_masks is None:
            self._solid = np.zeros((3, 1, 1), dtype=np.bool_)
            self._near = np.zeros((1, 1), dtype=np.bool_)
            self._use_solid = 0
        else:
            cross = (grid.shape[1] + 2, grid.shape[2] + 2)
            masks = [np.asarray(s, dtype=np.bool_) for s in solid_masks]
            if len(masks) != 3 or any(s.shape != cross for s in masks):
                raise ValueError(f"solid_masks: three bool arrays of shape {cross} expected")
            self._solid = np.ascontiguousarray(np.stack(masks))
            inner = self._solid[:, 1:-1, 1:-1].any(axis=0)
            near = np.zeros(cross, dtype=np.bool_)
            for dj in range(-2, 3):
                for dk in range(-2, 3):
                    near[1:-1, 1:-1] |= np.roll(inner, (dj, dk), axis=(0, 1))
            self._near = near
            self._use_solid = 1
        self._axis, n_slabs = slab_layout(grid.shape, grid.periodic)
        self._order = np.empty(m, dtype=np.int64)
        self._slab_start = np.empty(n_slabs + 1, dtype=np.int64)

        self.radius = radius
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

    def begin_stage(self, u: NDArray[np.float64], v: NDArray[np.float64],
                    w: NDArray[np.float64]) -> None:
        """With a ``slip_time``: the fluid velocity at the markers as the stage begins (u^{k-1},
        before the predictor), from which ``stage`` relaxes the slip."""
        place_markers(np.ascontiguousarray(self.particles.position, dtype=np.float64),
                      self.owner, self.offset, self.X)
        interpolate(u, v, w, self.X, self.dx, self.origin, self.periodic, self._U_from)

    def stage(self, u: NDArray[np.float64], v: NDArray[np.float64], w: NDArray[np.float64],
              k: int, zeta_dt: float) -> None:
        """RK stage k (0, 1, 2) of length zeta_dt = zeta_k dt: forcing (13), (14), (8) in place,
        coupling (3), (4) with (30)-(33), then the particles advance over the stage. With a
        ``slip_time`` tau (``begin_stage`` called first) the marker target is
        U_from + (zeta_k dt / tau) (U_d - U_from)."""
        relax = 1.0 if self.slip_time is None else zeta_dt / self.slip_time
        p = self.particles
        fixed = np.asarray(p.fixed, dtype=bool)
        position = np.ascontiguousarray(p.position, dtype=np.float64)
        velocity = np.where(fixed[:, None], 0.0, p.velocity)
        omega = np.where(fixed[:, None], 0.0, p.angular_velocity)
        if not self._has_history:
            self._integrals(u, v, w, self._momentum_prev, self._angular_prev)
            self._has_history = True

        place_markers(position, self.owner, self.offset, self.X)
        sort_into_slabs(self.X, self._axis, self.dx, self.grid.shape[self._axis],
                        int(self.periodic[self._axis]), self._slab_start.size - 1, self._order,
                        self._slab_start)
        kept_shares(self.X, self.dx, self._shape, self.origin, self.periodic, self._solid,
                    self._near, self._use_solid, self._kept, self._kept_moment)
        self.marker_force[:] = 0.0
        for _ in range(self.forcing_iterations):
            interpolate(u, v, w, self.X, self.dx, self.origin, self.periodic, self._U)
            marker_forces(self._U, self._U_from, relax, self.offset, self.owner, velocity, omega,
                          1.0 / zeta_dt, self._F, self.marker_force)
            spread(u, v, w, self.X, self._F, self.dV, zeta_dt, self.dx, self.origin,
                   self.periodic, self._order, self._slab_start)
            for c, f in enumerate((u, v, w)):
                refresh_ghosts(f, self.X, self.dx, self.origin[c], self.periodic)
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
        """Particles over the stage: with contacts, the sub-stepped (34)-(36) of engine.rigid;
        without, (34)-(36) with the fluid increments only (one trapezoidal step)."""
        p = self.particles
        if self.contacts is not None:
            from pipebed.engine.contacts import advance

            c = self.contacts
            advance(p, c.state, c.geometry, c.params, dv, dw, zeta_dt, c.n_sub)
            return
        old = np.array(p.velocity, dtype=np.float64)
        p.velocity[...] = old + dv
        p.angular_velocity[...] = np.asarray(p.angular_velocity) + dw
        p.position[...] = np.asarray(p.position) + 0.5 * zeta_dt * (old + p.velocity)
        for a in range(3):
            if self.periodic[a]:
                p.position[:, a] = np.mod(p.position[:, a], self.lengths[a])

    def state_arrays(self) -> dict[str, NDArray[np.float64]]:
        """History for a checkpoint: the internal-fluid integrals of the last stage."""
        return {"ibm_momentum_prev": self._momentum_prev.copy(),
                "ibm_angular_prev": self._angular_prev.copy(),
                "ibm_has_history": np.array([float(self._has_history)])}

    def load_state(self, d: Mapping[str, Any]) -> None:
        """Restore what ``state_arrays`` saved."""
        self._momentum_prev[:] = np.asarray(d["ibm_momentum_prev"])
        self._angular_prev[:] = np.asarray(d["ibm_angular_prev"])
        self._has_history = bool(np.asarray(d["ibm_has_history"]).ravel()[0])
