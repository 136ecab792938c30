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
keep it (``integrals.kept_shares``, ``integrals.marker_moments``): the weights dropped at a box
wall, and in a pipe those on points inside the pipe wall (reset by the next wall forcing), are
left out on both sides.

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
from typing import NamedTuple

import numpy as np
from numba import njit, prange
from numpy.typing import NDArray

from pipebed.engine.contacts.neighbours import counting_sort
from pipebed.engine.prefetch import prefetch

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
def _weights(t: float) -> tuple[float, float, float]:
    """phi(t + 1), phi(t), phi(t - 1) for -1/2 <= t <= 1/2 (the kernel of the module docstring):
    the middle point lies on the inner branch, sqrt(1 - 3 t^2), the outer two on the outer
    branch, where 1 - |r| is -t and t, so the three weights share one root q = sqrt(1 - 3 t^2):
    phi(t) = (1 + q) / 3 and phi(t +- 1) = (2 -+ 3 t - q) / 6. No branches, one square root for
    the three weights instead of three."""
    q = math.sqrt(1.0 - 3.0 * t * t)
    return (2.0 - 3.0 * t - q) / 6.0, (1.0 + q) / 3.0, (2.0 + 3.0 * t - q) / 6.0


@njit(inline="always", cache=True)
def wrap(i: int, n: int) -> int:
    """Periodic index i into 1..n, (i - 1) mod n + 1, with the integer division only for an
    index outside 1..n (a marker's stencil leaves the box by a few indices at most, so a compare
    replaces the division in almost every call)."""
    if i < 1 or i > n:
        return (i - 1) % n + 1
    return i


@njit(inline="always", cache=True)
def stencil(x: float, dx: float, org: float, n: int, periodic: int, lo: int,
            hi: int) -> tuple[int, int, int, float, float, float]:
    """Indices and weights of the 3-point kernel along one axis about the point nearest to x.

    Periodic: the indices wrap into 1..n. Otherwise an index outside lo..hi gets weight 0 and is
    clamped to the nearest index inside (so that it stays next to the marker).
    """
    s = x / dx - org
    c = int(math.floor(s + 0.5))
    w0, w1, w2 = _weights(s - c)
    i0, i1, i2 = c - 1, c, c + 1
    if periodic:
        i0, i1, i2 = wrap(i0, n), wrap(i1, n), wrap(i2, n)
    else:
        if i0 < lo or i0 > hi:
            i0, w0 = min(max(i0, lo), hi), 0.0
        if i1 < lo or i1 > hi:
            i1, w1 = min(max(i1, lo), hi), 0.0
        if i2 < lo or i2 > hi:
            i2, w2 = min(max(i2, lo), hi), 0.0
    return i0, i1, i2, w0, w1, w2


class Spheres(NamedTuple):
    """Which sphere the markers belong to, for the cache hints of ``interpolate`` and
    ``interpolate_pair``: the markers of sphere p are first[p]:first[p + 1] (owner[ml] = p), its
    centre ``centre[p]`` where the markers were placed, its radius ``radius[p]``."""

    first: NDArray[np.int64]
    owner: NDArray[np.int64]
    centre: NDArray[np.float64]
    radius: NDArray[np.float64]


@njit(inline="always", cache=True)
def _hint_index(i: int, n: int, periodic: int) -> int:
    """A padded index near i inside the array: wrapped into 1..n, or clamped to 0..n + 1."""
    if periodic:
        return wrap(i, n)
    return min(max(i, 0), n + 1)


@njit(inline="always", cache=True)
def _hint_next_sphere(f0: NDArray[np.float64], f1: NDArray[np.float64],
                      f2: NDArray[np.float64], g0: NDArray[np.float64], g1: NDArray[np.float64],
                      g2: NDArray[np.float64], pair: bool, spheres: Spheres, ml: int, dx: float,
                      periodic: NDArray[np.int8]) -> None:
    """Cache hints for the sphere after the one of marker ml: the grid lines along z that its
    markers' stencils can read (the rows (i, j) within R / dx + 2 of its centre, each from
    k_c - R / dx - 2 to k_c + R / dx + 2), shared out over the markers of this sphere, so that
    each marker hints a few lines and the next sphere's values arrive while this one is summed.
    The fields f0, f1, f2, and g0, g1, g2 too when ``pair``. No value changes: a hint only
    decides when a line is loaded."""
    p = spheres.owner[ml]
    q = p + 1
    if q >= spheres.radius.size:
        return
    n_l = spheres.first[q] - spheres.first[p]
    own = ml - spheres.first[p]
    nx, ny, nz = f0.shape[0] - 2, f0.shape[1] - 2, f0.shape[2] - 2
    reach = spheres.radius[q] / dx + 2.0
    h = int(reach)
    side = 2 * h + 1
    rows = side * side
    ci = int(math.floor(spheres.centre[q, 0] / dx)) + 1
    cj = int(math.floor(spheres.centre[q, 1] / dx)) + 1
    ck = int(math.floor(spheres.centre[q, 2] / dx)) + 1
    klo = _hint_index(ck - h, nz, periodic[2])
    khi = _hint_index(ck + h, nz, periodic[2])
    if khi < klo:  # across a periodic boundary in z: no hints for this sphere
        return
    for r in range(own * rows // n_l, (own + 1) * rows // n_l):
        a, b = r // side - h, r % side - h
        if a * a + b * b > reach * reach:
            continue
        i = _hint_index(ci + a, nx, periodic[0])
        j = _hint_index(cj + b, ny, periodic[1])
        for k in range(klo, khi + 8, 8):
            k = min(k, khi)
            prefetch(f0, i, j, k)
            prefetch(f1, i, j, k)
            prefetch(f2, i, j, k)
            if pair:
                prefetch(g0, i, j, k)
                prefetch(g1, i, j, k)
                prefetch(g2, i, j, k)


@njit(inline="always", cache=True)
def _plane(f: NDArray[np.float64], i: int, j0: int, j1: int, j2: int, k0: int, k1: int, k2: int,
           b0: float, b1: float, b2: float, c0: float, c1: float, c2: float) -> float:
    return (b0 * (c0 * f[i, j0, k0] + c1 * f[i, j0, k1] + c2 * f[i, j0, k2])
            + b1 * (c0 * f[i, j1, k0] + c1 * f[i, j1, k1] + c2 * f[i, j1, k2])
            + b2 * (c0 * f[i, j2, k0] + c1 * f[i, j2, k1] + c2 * f[i, j2, k2]))


@njit(inline="always", cache=True)
def _interp_one(f: NDArray[np.float64], i0: int, i1: int, i2: int, j0: int, j1: int, j2: int,
                k0: int, k1: int, k2: int, a0: float, a1: float, a2: float, b0: float,
                b1: float, b2: float, c0: float, c1: float, c2: float) -> float:
    return (a0 * _plane(f, i0, j0, j1, j2, k0, k1, k2, b0, b1, b2, c0, c1, c2)
            + a1 * _plane(f, i1, j0, j1, j2, k0, k1, k2, b0, b1, b2, c0, c1, c2)
            + a2 * _plane(f, i2, j0, j1, j2, k0, k1, k2, b0, b1, b2, c0, c1, c2))


@njit(parallel=True, cache=True)
def interpolate(u: NDArray[np.float64], v: NDArray[np.float64], w: NDArray[np.float64],
                X: NDArray[np.float64], dx: float, origin: NDArray[np.float64],
                periodic: NDArray[np.int8], out: NDArray[np.float64],
                spheres: Spheres | None = None) -> None:
    """Velocity at the markers, out[ml, c] = U_c(X_l) (section 5, first step):

        U_c(X_l) = sum_ijk u_c[ijk] delta_h(x_c[ijk] - X_l) dx^3

    On the staggered grid component c is offset along axis a by origin[c, a]: 0 along its own
    axis, -1/2 along the other two. So each axis has two stencils, the face one (component a) and
    the centre one (the other two components, origin[c, a] equal for c != a): six evaluations of
    the kernel's weights per marker, shared by the three components, instead of nine.

    With ``spheres`` (the markers listed sphere by sphere) each marker also hints a share of the
    next sphere's grid lines to the cache (``_hint_next_sphere``): the same sums, sooner.
    """
    nx, ny, nz = u.shape[0] - 2, u.shape[1] - 2, u.shape[2] - 2
    for ml in prange(X.shape[0]):
        if spheres is not None:
            _hint_next_sphere(u, v, w, u, v, w, False, spheres, ml, dx, periodic)
        x, y, z = X[ml, 0], X[ml, 1], X[ml, 2]
        fi0, fi1, fi2, fa0, fa1, fa2 = stencil(x, dx, origin[0, 0], nx, periodic[0], 0, nx + 1)
        ci0, ci1, ci2, ca0, ca1, ca2 = stencil(x, dx, origin[1, 0], nx, periodic[0], 0, nx + 1)
        fj0, fj1, fj2, fb0, fb1, fb2 = stencil(y, dx, origin[1, 1], ny, periodic[1], 0, ny + 1)
        cj0, cj1, cj2, cb0, cb1, cb2 = stencil(y, dx, origin[0, 1], ny, periodic[1], 0, ny + 1)
        fk0, fk1, fk2, fc0, fc1, fc2 = stencil(z, dx, origin[2, 2], nz, periodic[2], 0, nz + 1)
        ck0, ck1, ck2, cc0, cc1, cc2 = stencil(z, dx, origin[0, 2], nz, periodic[2], 0, nz + 1)
        out[ml, 0] = _interp_one(u, fi0, fi1, fi2, cj0, cj1, cj2, ck0, ck1, ck2,
                                 fa0, fa1, fa2, cb0, cb1, cb2, cc0, cc1, cc2)
        out[ml, 1] = _interp_one(v, ci0, ci1, ci2, fj0, fj1, fj2, ck0, ck1, ck2,
                                 ca0, ca1, ca2, fb0, fb1, fb2, cc0, cc1, cc2)
        out[ml, 2] = _interp_one(w, ci0, ci1, ci2, cj0, cj1, cj2, fk0, fk1, fk2,
                                 ca0, ca1, ca2, cb0, cb1, cb2, fc0, fc1, fc2)


@njit(parallel=True, cache=True)
def interpolate_pair(u0: NDArray[np.float64], v0: NDArray[np.float64], w0: NDArray[np.float64],
                     u: NDArray[np.float64], v: NDArray[np.float64], w: NDArray[np.float64],
                     X: NDArray[np.float64], dx: float, origin: NDArray[np.float64],
                     periodic: NDArray[np.int8], out0: NDArray[np.float64],
                     out: NDArray[np.float64], spheres: Spheres | None = None) -> None:
    """``interpolate`` of two sets of fields at the same markers, the six stencils of each
    marker evaluated once for both: out0[ml, c] = U_c(X_l) of (u0, v0, w0) and out[ml, c] of
    (u, v, w), U_c(X_l) = sum_ijk u_c[ijk] delta_h(x_c[ijk] - X_l) dx^3 (section 5), each the
    same sum as ``interpolate`` gives (``spheres``: the cache hints of ``interpolate``, for both
    sets)."""
    nx, ny, nz = u.shape[0] - 2, u.shape[1] - 2, u.shape[2] - 2
    for ml in prange(X.shape[0]):
        if spheres is not None:
            _hint_next_sphere(u0, v0, w0, u, v, w, True, spheres, ml, dx, periodic)
        x, y, z = X[ml, 0], X[ml, 1], X[ml, 2]
        fi0, fi1, fi2, fa0, fa1, fa2 = stencil(x, dx, origin[0, 0], nx, periodic[0], 0, nx + 1)
        ci0, ci1, ci2, ca0, ca1, ca2 = stencil(x, dx, origin[1, 0], nx, periodic[0], 0, nx + 1)
        fj0, fj1, fj2, fb0, fb1, fb2 = stencil(y, dx, origin[1, 1], ny, periodic[1], 0, ny + 1)
        cj0, cj1, cj2, cb0, cb1, cb2 = stencil(y, dx, origin[0, 1], ny, periodic[1], 0, ny + 1)
        fk0, fk1, fk2, fc0, fc1, fc2 = stencil(z, dx, origin[2, 2], nz, periodic[2], 0, nz + 1)
        ck0, ck1, ck2, cc0, cc1, cc2 = stencil(z, dx, origin[0, 2], nz, periodic[2], 0, nz + 1)
        out0[ml, 0] = _interp_one(u0, fi0, fi1, fi2, cj0, cj1, cj2, ck0, ck1, ck2,
                                  fa0, fa1, fa2, cb0, cb1, cb2, cc0, cc1, cc2)
        out[ml, 0] = _interp_one(u, fi0, fi1, fi2, cj0, cj1, cj2, ck0, ck1, ck2,
                                 fa0, fa1, fa2, cb0, cb1, cb2, cc0, cc1, cc2)
        out0[ml, 1] = _interp_one(v0, ci0, ci1, ci2, fj0, fj1, fj2, ck0, ck1, ck2,
                                  ca0, ca1, ca2, fb0, fb1, fb2, cc0, cc1, cc2)
        out[ml, 1] = _interp_one(v, ci0, ci1, ci2, fj0, fj1, fj2, ck0, ck1, ck2,
                                 ca0, ca1, ca2, fb0, fb1, fb2, cc0, cc1, cc2)
        out0[ml, 2] = _interp_one(w0, ci0, ci1, ci2, cj0, cj1, cj2, fk0, fk1, fk2,
                                  ca0, ca1, ca2, cb0, cb1, cb2, fc0, fc1, fc2)
        out[ml, 2] = _interp_one(w, ci0, ci1, ci2, cj0, cj1, cj2, fk0, fk1, fk2,
                                 ca0, ca1, ca2, cb0, cb1, cb2, fc0, fc1, fc2)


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
def last_fluid(n: int, org: float, periodic: int) -> int:
    """Last interior index that holds fluid: n, except for the wall-normal component along a
    wall axis, whose index n is the wall face (held at zero)."""
    if not periodic and org == 0.0:
        return n - 1
    return n


@njit(inline="always", cache=True)
def _spread_one(f: NDArray[np.float64], i0: int, i1: int, i2: int, j0: int, j1: int, j2: int,
                k0: int, k1: int, k2: int, a0: float, a1: float, a2: float, b0: float,
                b1: float, b2: float, c0: float, c1: float, c2: float, value: float) -> None:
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
    in parallel, then odd ones, so no two threads write the same point. As in ``interpolate``,
    six evaluations of the weights per marker (face and centre stencil per axis) serve the three
    components; along a wall axis the face stencil stops at n - 1 (``last_fluid``).
    """
    nx, ny, nz = u.shape[0] - 2, u.shape[1] - 2, u.shape[2] - 2
    fx = last_fluid(nx, origin[0, 0], periodic[0])
    fy = last_fluid(ny, origin[1, 1], periodic[1])
    fz = last_fluid(nz, origin[2, 2], periodic[2])
    cx = last_fluid(nx, origin[1, 0], periodic[0])
    cy = last_fluid(ny, origin[0, 1], periodic[1])
    cz = last_fluid(nz, origin[0, 2], periodic[2])
    n_slabs = slab_start.size - 1
    inv_vol = 1.0 / (dx * dx * dx)
    for parity in range(2):
        for t in prange((n_slabs - parity + 1) // 2):
            s = 2 * t + parity
            for q in range(slab_start[s], slab_start[s + 1]):
                ml = order[q]
                c = scale * dV[ml] * inv_vol
                x, y, z = X[ml, 0], X[ml, 1], X[ml, 2]
                fi0, fi1, fi2, fa0, fa1, fa2 = stencil(x, dx, origin[0, 0], nx, periodic[0], 1, fx)
                ci0, ci1, ci2, ca0, ca1, ca2 = stencil(x, dx, origin[1, 0], nx, periodic[0], 1, cx)
                fj0, fj1, fj2, fb0, fb1, fb2 = stencil(y, dx, origin[1, 1], ny, periodic[1], 1, fy)
                cj0, cj1, cj2, cb0, cb1, cb2 = stencil(y, dx, origin[0, 1], ny, periodic[1], 1, cy)
                fk0, fk1, fk2, fc0, fc1, fc2 = stencil(z, dx, origin[2, 2], nz, periodic[2], 1, fz)
                ck0, ck1, ck2, cc0, cc1, cc2 = stencil(z, dx, origin[0, 2], nz, periodic[2], 1, cz)
                _spread_one(u, fi0, fi1, fi2, cj0, cj1, cj2, ck0, ck1, ck2,
                            fa0, fa1, fa2, cb0, cb1, cb2, cc0, cc1, cc2, c * F[ml, 0])
                _spread_one(v, ci0, ci1, ci2, fj0, fj1, fj2, ck0, ck1, ck2,
                            ca0, ca1, ca2, fb0, fb1, fb2, cc0, cc1, cc2, c * F[ml, 1])
                _spread_one(w, ci0, ci1, ci2, cj0, cj1, cj2, fk0, fk1, fk2,
                            ca0, ca1, ca2, cb0, cb1, cb2, fc0, fc1, fc2, c * F[ml, 2])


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


@njit(inline="always", cache=True)
def _interior(x: float, y: float, z: float, dx: float, org: NDArray[np.float64], nx: int, ny: int,
              nz: int) -> bool:
    """Whether the stencil's centre index per axis (as in ``stencil``) is 3..n-2 on every axis,
    which puts the whole stencil inside 2..n-1, on no boundary plane (its weights unevaluated)."""
    ci = int(math.floor(x / dx - org[0] + 0.5))
    cj = int(math.floor(y / dx - org[1] + 0.5))
    ck = int(math.floor(z / dx - org[2] + 0.5))
    return 3 <= ci <= nx - 2 and 3 <= cj <= ny - 2 and 3 <= ck <= nz - 2


@njit(inline="always", cache=True)
def _refresh_marker(f: NDArray[np.float64], x: float, y: float, z: float, dx: float,
                    org: NDArray[np.float64], periodic: NDArray[np.int8]) -> None:
    """The ghost images of the points of one marker's stencil in f, if one lies on a boundary
    plane (index 1 or n along some axis)."""
    nx, ny, nz = f.shape[0] - 2, f.shape[1] - 2, f.shape[2] - 2
    i0, i1, i2, _, _, _ = stencil(x, dx, org[0], nx, periodic[0], 1, nx)
    j0, j1, j2, _, _, _ = stencil(y, dx, org[1], ny, periodic[1], 1, ny)
    k0, k1, k2, _, _, _ = stencil(z, dx, org[2], nz, periodic[2], 1, nz)
    near = (min(i0, i1, i2) == 1 or max(i0, i1, i2) == nx or min(j0, j1, j2) == 1
            or max(j0, j1, j2) == ny or min(k0, k1, k2) == 1 or max(k0, k1, k2) == nz)
    if not near:
        return
    for i in (i0, i1, i2):
        for j in (j0, j1, j2):
            for k in (k0, k1, k2):
                _refresh_point(f, i, j, k, org, periodic)


@njit(cache=True)
def refresh_ghosts(f: NDArray[np.float64], X: NDArray[np.float64], dx: float,
                   org: NDArray[np.float64], periodic: NDArray[np.int8]) -> None:
    """After ``spread``: the ghost images (docs/conventions.md) of the boundary points that the
    markers wrote, so that ghosts valid before spreading are valid after it, as if the whole
    ghost layer had been refilled (``boundary.fill_ghosts``), at the cost of the few markers near
    a boundary. One field, serial; the markers whose stencil touches no boundary plane are told
    apart by the stencil's centre index alone (``_interior``). ``ParticleModel`` runs the same
    for the three fields as ``near_boundary`` + ``refresh_near_ghosts``."""
    nx, ny, nz = f.shape[0] - 2, f.shape[1] - 2, f.shape[2] - 2
    for ml in range(X.shape[0]):
        x, y, z = X[ml, 0], X[ml, 1], X[ml, 2]
        if not _interior(x, y, z, dx, org, nx, ny, nz):
            _refresh_marker(f, x, y, z, dx, org, periodic)


@njit(parallel=True, cache=True)
def near_boundary(X: NDArray[np.float64], dx: float, origin: NDArray[np.float64],
                  shape: NDArray[np.int64], near: NDArray[np.bool_]) -> None:
    """near[ml]: whether the stencil of marker ml may touch a boundary plane for some velocity
    component c (centre index outside 3..n-2 along some axis, ``_interior`` with origin[c];
    ``shape`` = (nx, ny, nz)), in parallel: the markers whose ghosts ``refresh_near_ghosts``
    visits. A marker with 4 + max_c origin[c, a] <= x_a / dx <= n_a - 3 + min_c origin[c, a] on
    every axis has every centre index in 4..n-3 (the margin of one index covers the rounding
    of x_a / dx - origin + 1/2) and is told interior without the floors."""
    nx, ny, nz = shape[0], shape[1], shape[2]
    lx = 4.0 + max(origin[0, 0], origin[1, 0], origin[2, 0])
    ly = 4.0 + max(origin[0, 1], origin[1, 1], origin[2, 1])
    lz = 4.0 + max(origin[0, 2], origin[1, 2], origin[2, 2])
    hx = nx - 3.0 + min(origin[0, 0], origin[1, 0], origin[2, 0])
    hy = ny - 3.0 + min(origin[0, 1], origin[1, 1], origin[2, 1])
    hz = nz - 3.0 + min(origin[0, 2], origin[1, 2], origin[2, 2])
    for ml in prange(X.shape[0]):
        x, y, z = X[ml, 0], X[ml, 1], X[ml, 2]
        sx, sy, sz = x / dx, y / dx, z / dx
        if lx <= sx <= hx and ly <= sy <= hy and lz <= sz <= hz:
            near[ml] = False
            continue
        near[ml] = not (_interior(x, y, z, dx, origin[0], nx, ny, nz)
                        and _interior(x, y, z, dx, origin[1], nx, ny, nz)
                        and _interior(x, y, z, dx, origin[2], nx, ny, nz))


@njit(cache=True)
def refresh_near_ghosts(u: NDArray[np.float64], v: NDArray[np.float64], w: NDArray[np.float64],
                        X: NDArray[np.float64], near: NDArray[np.bool_], dx: float,
                        origin: NDArray[np.float64], periodic: NDArray[np.int8]) -> None:
    """``refresh_ghosts`` of u, v, w at once over the markers flagged by ``near_boundary``
    (serial: a ghost point may be the image of two markers' points). The same writes as the
    three calls: a ghost write reads an interior point, which no ghost write changes, so the
    order of the markers and fields does not matter."""
    for ml in range(X.shape[0]):
        if near[ml]:
            x, y, z = X[ml, 0], X[ml, 1], X[ml, 2]
            _refresh_marker(u, x, y, z, dx, origin[0], periodic)
            _refresh_marker(v, x, y, z, dx, origin[1], periodic)
            _refresh_marker(w, x, y, z, dx, origin[2], periodic)


def slab_layout(shape: tuple[int, int, int], periodic: tuple[bool, bool, bool]) -> tuple[int, int]:
    """Colouring axis (the one with most cells) and slab count (even along a periodic axis)."""
    axis = int(np.argmax(shape))
    n = shape[axis]
    n_slabs = 2 * (n // (2 * SLAB_WIDTH)) if periodic[axis] else n // SLAB_WIDTH
    return axis, max(1, n_slabs)


def sort_into_slabs(X: NDArray[np.float64], axis: int, dx: float, n: int, periodic: int,
                    n_slabs: int, order: NDArray[np.int64], slab_start: NDArray[np.int64]) -> None:
    """Counting sort of the markers by slab, slab s = min(cell // SLAB_WIDTH, n_slabs - 1) with
    cell = floor(X_axis / dx) (wrapped into 0..n-1 along a periodic axis, clipped otherwise):
    ``marker_slabs``, then ``counting_sort`` (``ParticleModel`` keeps the slab array between
    stages)."""
    slab = np.empty(X.shape[0], dtype=np.int32)
    marker_slabs(X, axis, dx, n, periodic, n_slabs, slab)
    counting_sort(slab, order, slab_start)


@njit(parallel=True, cache=True)
def marker_slabs(X: NDArray[np.float64], axis: int, dx: float, n: int, periodic: int,
                 n_slabs: int, slab: NDArray[np.int32]) -> None:
    """slab[ml]: the colouring slab of marker ml (``sort_into_slabs``), in parallel."""
    for ml in prange(X.shape[0]):
        slab[ml] = _slab(X[ml, axis], dx, n, periodic, n_slabs)


@njit(inline="always", cache=True)
def _slab(x: float, dx: float, n: int, periodic: int, n_slabs: int) -> int:
    c = int(math.floor(x / dx))
    c = wrap(c + 1, n) - 1 if periodic else min(max(c, 0), n - 1)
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
