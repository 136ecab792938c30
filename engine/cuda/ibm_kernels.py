"""Uhlmann's IBM for rigid spheres (method.md section 5) as Numba CUDA kernels.

Each kernel is the device twin of a CPU kernel of ``engine.ibm.kernels`` / ``engine.ibm.integrals``
with the same arithmetic, term for term: the conventions (padded staggered fields, ``origin``,
``periodic``, the 3-point kernel of Roma et al. 1999, the ghost images) are those of
``engine.ibm.kernels``, whose scalar functions ``stencil`` (the kernel's indices and weights) and
``_image`` (a ghost's index and sign) the kernels call as they are: Numba's CUDA target compiles
an ``@njit`` function called from a kernel as a device function. Only the order of some sums
differs: spreading adds with ``cuda.atomic.add`` (float64) in whatever order the threads arrive,
instead of the CPU's race-free colouring by slabs, and the internal integrals (32), (33) sum per
plane of the grid and then over the planes. Results agree with the CPU to rounding
(tests/test_cuda_particles.py, 1e-12 relative to the field scale).

Every kernel is a grid-stride loop over its indices: one per marker (``place_markers``,
``marker_forces``, ``kept_shares``), per marker and component (``interpolate``, ``spread``,
``refresh_ghosts``), per particle (``marker_moments``, ``integrals_reduce``) or per particle,
component and grid plane (``integrals_planes``); ``launch(n)`` gives the launch shape for n
indices. Fields are numba
device arrays of shape (nx + 2, ny + 2, nz + 2); ``pack`` is the particle state the model keeps on
the device (``PACK_*`` columns, ``engine.cuda.rigid``). The solid masks are uint8.
"""

from __future__ import annotations

import math

from numba import config, cuda

from pipebed.engine.cuda.rigid import (
    PACK_FIXED,
    PACK_OMEGA,
    PACK_POSITION,
    PACK_VELOCITY,
    Array,
)
from pipebed.engine.ibm.kernels import _image
from pipebed.engine.ibm.kernels import stencil as _stencil

THREADS = 128
"""Threads per block of every kernel here on a GPU."""
SIMULATOR_THREADS = 8
"""Threads of the one block a launch runs under the CUDA simulator (each a Python thread)."""


def launch(n: int) -> tuple[int, int]:
    """(blocks, threads) for n indices: one thread each on a GPU; under the simulator one block
    of ``SIMULATOR_THREADS``, which the grid-stride loops of the kernels spread over all n."""
    if config.ENABLE_CUDASIM:
        return 1, SIMULATOR_THREADS
    return max(1, (n + THREADS - 1) // THREADS), THREADS


# ---- the regularised delta function and the stencils (engine.ibm.kernels) ----------------------
@cuda.jit(device=True)
def _last_fluid(n: int, org: float, periodic: int) -> int:
    """Last interior index holding fluid (``kernels.last_fluid``)."""
    if not periodic and org == 0.0:
        return n - 1
    return n


@cuda.jit(device=True)
def _plane(f: Array, i: int, j0: int, j1: int, j2: int, k0: int, k1: int, k2: int, b0: float,
           b1: float, b2: float, c0: float, c1: float, c2: float) -> float:
    return (b0 * (c0 * f[i, j0, k0] + c1 * f[i, j0, k1] + c2 * f[i, j0, k2])
            + b1 * (c0 * f[i, j1, k0] + c1 * f[i, j1, k1] + c2 * f[i, j1, k2])
            + b2 * (c0 * f[i, j2, k0] + c1 * f[i, j2, k1] + c2 * f[i, j2, k2]))


@cuda.jit(device=True)
def _select(u: Array, v: Array, w: Array, c: int) -> Array:
    """Component c of the velocity."""
    if c == 0:
        return u
    if c == 1:
        return v
    return w


# ---- markers ----------------------------------------------------------------------------------
@cuda.jit
def place_markers(pack: Array, owner: Array, offset: Array, X: Array) -> None:
    """Marker positions from the rigid motion, X_l = x_c(owner_l) + R_r e_l (e_l the unit
    points of (15), (16); ``kernels.place_markers``). One index per marker."""
    for ml in range(cuda.grid(1), X.shape[0], cuda.gridsize(1)):
        p = owner[ml]
        for a in range(3):
            X[ml, a] = pack[p, PACK_POSITION + a] + offset[ml, a]


@cuda.jit
def interpolate(u: Array, v: Array, w: Array, X: Array, dx: float, origin: Array, periodic: Array,
                out: Array) -> None:
    """Velocity at the markers (section 5, first step; ``kernels.interpolate``):

        U_c(X_l) = sum_ijk u_c[ijk] delta_h(x_c[ijk] - X_l) dx^3

    One index per marker and component (index t: marker t // 3, component t % 3)."""
    for t in range(cuda.grid(1), 3 * X.shape[0], cuda.gridsize(1)):
        ml, c = t // 3, t % 3
        f = _select(u, v, w, c)
        nx, ny, nz = f.shape[0] - 2, f.shape[1] - 2, f.shape[2] - 2
        i0, i1, i2, a0, a1, a2 = _stencil(X[ml, 0], dx, origin[c, 0], nx, periodic[0], 0, nx + 1)
        j0, j1, j2, b0, b1, b2 = _stencil(X[ml, 1], dx, origin[c, 1], ny, periodic[1], 0, ny + 1)
        k0, k1, k2, c0, c1, c2 = _stencil(X[ml, 2], dx, origin[c, 2], nz, periodic[2], 0, nz + 1)
        out[ml, c] = (a0 * _plane(f, i0, j0, j1, j2, k0, k1, k2, b0, b1, b2, c0, c1, c2)
                      + a1 * _plane(f, i1, j0, j1, j2, k0, k1, k2, b0, b1, b2, c0, c1, c2)
                      + a2 * _plane(f, i2, j0, j1, j2, k0, k1, k2, b0, b1, b2, c0, c1, c2))


@cuda.jit
def marker_forces(U: Array, U_from: Array, relax: float, offset: Array, owner: Array, pack: Array,
                  inv_zdt: float, F: Array, F_total: Array, first_iteration: int) -> None:
    """Marker force (13), (14) of one multi-direct forcing iteration (``kernels.marker_forces``):

        U_d = u_c + w_c x (X_l - x_c)                                             (13)
        U_t = U_d  (relax = 1),  else  U_from + relax (U_d - U_from)
        F_l = (U_t - U(X_l)) / (zeta_k dt),   F_total += F_l                     (14)

    u_c, w_c from ``pack``, zero for a fixed particle; F_total = F_l on the first iteration
    (``first_iteration``), so it needs no zeroing. One index per marker."""
    for ml in range(cuda.grid(1), U.shape[0], cuda.gridsize(1)):
        p = owner[ml]
        still = pack[p, PACK_FIXED] != 0.0
        vx = 0.0 if still else pack[p, PACK_VELOCITY]
        vy = 0.0 if still else pack[p, PACK_VELOCITY + 1]
        vz = 0.0 if still else pack[p, PACK_VELOCITY + 2]
        ox = 0.0 if still else pack[p, PACK_OMEGA]
        oy = 0.0 if still else pack[p, PACK_OMEGA + 1]
        oz = 0.0 if still else pack[p, PACK_OMEGA + 2]
        rx, ry, rz = offset[ml, 0], offset[ml, 1], offset[ml, 2]
        ud0 = vx + oy * rz - oz * ry
        ud1 = vy + oz * rx - ox * rz
        ud2 = vz + ox * ry - oy * rx
        if relax != 1.0:
            ud0 = U_from[ml, 0] + relax * (ud0 - U_from[ml, 0])
            ud1 = U_from[ml, 1] + relax * (ud1 - U_from[ml, 1])
            ud2 = U_from[ml, 2] + relax * (ud2 - U_from[ml, 2])
        F[ml, 0] = (ud0 - U[ml, 0]) * inv_zdt
        F[ml, 1] = (ud1 - U[ml, 1]) * inv_zdt
        F[ml, 2] = (ud2 - U[ml, 2]) * inv_zdt
        if first_iteration:
            F_total[ml, 0] = F[ml, 0]
            F_total[ml, 1] = F[ml, 1]
            F_total[ml, 2] = F[ml, 2]
        else:
            F_total[ml, 0] += F[ml, 0]
            F_total[ml, 1] += F[ml, 1]
            F_total[ml, 2] += F[ml, 2]


# ---- spreading and the ghost images -----------------------------------------------------------
@cuda.jit
def spread(u: Array, v: Array, w: Array, X: Array, F: Array, dV: Array, scale: float, dx: float,
           origin: Array, periodic: Array) -> None:
    """Add scale * f to the fields, the marker forces spread with the same kernel (8):

        f_c[ijk] = sum_l F_lc delta_h(x_c[ijk] - X_l) dV_l

    (scale = zeta_k dt: u*** = u** + zeta_k dt f; ``kernels.spread``). One index per marker and
    component; the 27 additions of a stencil are float64 ``cuda.atomic.add``, so markers whose
    stencils overlap need no colouring (the sums come out in arrival order)."""
    for t in range(cuda.grid(1), 3 * X.shape[0], cuda.gridsize(1)):
        ml, c = t // 3, t % 3
        f = _select(u, v, w, c)
        nx, ny, nz = f.shape[0] - 2, f.shape[1] - 2, f.shape[2] - 2
        hx = _last_fluid(nx, origin[c, 0], periodic[0])
        hy = _last_fluid(ny, origin[c, 1], periodic[1])
        hz = _last_fluid(nz, origin[c, 2], periodic[2])
        i0, i1, i2, a0, a1, a2 = _stencil(X[ml, 0], dx, origin[c, 0], nx, periodic[0], 1, hx)
        j0, j1, j2, b0, b1, b2 = _stencil(X[ml, 1], dx, origin[c, 1], ny, periodic[1], 1, hy)
        k0, k1, k2, c0, c1, c2 = _stencil(X[ml, 2], dx, origin[c, 2], nz, periodic[2], 1, hz)
        value = scale * dV[ml] * (1.0 / (dx * dx * dx)) * F[ml, c]
        for di in range(3):
            i, a = (i0, a0) if di == 0 else ((i1, a1) if di == 1 else (i2, a2))
            va = value * a
            for dj in range(3):
                j, b = (j0, b0) if dj == 0 else ((j1, b1) if dj == 1 else (j2, b2))
                ab = va * b
                cuda.atomic.add(f, (i, j, k0), ab * c0)
                cuda.atomic.add(f, (i, j, k1), ab * c1)
                cuda.atomic.add(f, (i, j, k2), ab * c2)


@cuda.jit(device=True)
def _refresh_point(f: Array, i: int, j: int, k: int, o0: float, o1: float, o2: float,
                   periodic: Array) -> None:
    nx, ny, nz = f.shape[0] - 2, f.shape[1] - 2, f.shape[2] - 2
    gi, si = _image(i, nx, o0, periodic[0])
    gj, sj = _image(j, ny, o1, periodic[1])
    gk, sk = _image(k, nz, o2, periodic[2])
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


@cuda.jit
def refresh_ghosts(u: Array, v: Array, w: Array, X: Array, dx: float, origin: Array,
                   periodic: Array) -> None:
    """After ``spread``, in a launch of its own: the ghost images (docs/conventions.md) of the
    boundary points the markers wrote, so that the ghosts stay valid (``kernels.refresh_ghosts``,
    for the three components at once). One index per marker and component; threads only read
    interior points and write ghost points, and two threads writing one ghost write the same
    value."""
    for t in range(cuda.grid(1), 3 * X.shape[0], cuda.gridsize(1)):
        ml, c = t // 3, t % 3
        f = _select(u, v, w, c)
        o0, o1, o2 = origin[c, 0], origin[c, 1], origin[c, 2]
        nx, ny, nz = f.shape[0] - 2, f.shape[1] - 2, f.shape[2] - 2
        i0, i1, i2, _, _, _ = _stencil(X[ml, 0], dx, o0, nx, periodic[0], 1, nx)
        j0, j1, j2, _, _, _ = _stencil(X[ml, 1], dx, o1, ny, periodic[1], 1, ny)
        k0, k1, k2, _, _, _ = _stencil(X[ml, 2], dx, o2, nz, periodic[2], 1, nz)
        near = (min(i0, i1, i2) == 1 or max(i0, i1, i2) == nx or min(j0, j1, j2) == 1
                or max(j0, j1, j2) == ny or min(k0, k1, k2) == 1 or max(k0, k1, k2) == nz)
        if not near:
            continue
        for di in range(3):
            i = i0 if di == 0 else (i1 if di == 1 else i2)
            for dj in range(3):
                j = j0 if dj == 0 else (j1 if dj == 1 else j2)
                for dk in range(3):
                    k = k0 if dk == 0 else (k1 if dk == 1 else k2)
                    _refresh_point(f, i, j, k, o0, o1, o2, periodic)


# ---- the reaction on the spheres (30), (31) --------------------------------------------------
@cuda.jit(device=True)
def _axis_share(x: float, dx: float, org: float, n: int, periodic: int,
                hi: int) -> tuple[float, float]:
    """Kept weight along one axis and its first moment (``integrals._axis_share``)."""
    if periodic:
        return 1.0, 0.0
    s = x / dx - org
    c = math.floor(s + 0.5)
    _, _, _, w0, w1, w2 = _stencil(x, dx, org, n, periodic, 1, hi)
    return w0 + w1 + w2, ((c - 1.0 - s) * w0 + (c - s) * w1 + (c + 1.0 - s) * w2) * dx


@cuda.jit(device=True)
def _mask_share(solid: Array, comp: int, y: float, z: float, dx: float, o1: float, o2: float,
                n1: int, n2: int, p1: int, p2: int, h1: int,
                h2: int) -> tuple[float, float, float, bool]:
    """Cross-section share of component ``comp``'s stencil on the points not solid, with its
    first moments, and whether any weighted point is solid (``integrals._mask_share``)."""
    j0, j1, j2, b0, b1, b2 = _stencil(y, dx, o1, n1, p1, 1, h1)
    k0, k1, k2, c0, c1, c2 = _stencil(z, dx, o2, n2, p2, 1, h2)
    if not (solid[comp, j0, k0] or solid[comp, j0, k1] or solid[comp, j0, k2]
            or solid[comp, j1, k0] or solid[comp, j1, k1] or solid[comp, j1, k2]
            or solid[comp, j2, k0] or solid[comp, j2, k1] or solid[comp, j2, k2]):
        return 1.0, 0.0, 0.0, False
    sy, sz = y / dx - o1, z / dx - o2
    cy, cz = math.floor(sy + 0.5), math.floor(sz + 0.5)
    ry0, ry1, ry2 = (cy - 1.0 - sy) * dx, (cy - sy) * dx, (cy + 1.0 - sy) * dx
    rz0, rz1, rz2 = (cz - 1.0 - sz) * dx, (cz - sz) * dx, (cz + 1.0 - sz) * dx
    S = 0.0
    Sy = 0.0
    Sz = 0.0
    for dj in range(3):
        j, b, ry = (j0, b0, ry0) if dj == 0 else ((j1, b1, ry1) if dj == 1 else (j2, b2, ry2))
        row = 0.0
        rowz = 0.0
        if not solid[comp, j, k0]:
            row += c0
            rowz += c0 * rz0
        if not solid[comp, j, k1]:
            row += c1
            rowz += c1 * rz1
        if not solid[comp, j, k2]:
            row += c2
            rowz += c2 * rz2
        S += b * row
        Sy += b * ry * row
        Sz += b * rowz
    return S, Sy, Sz, True


@cuda.jit
def kept_shares(X: Array, dx: float, shape: Array, origin: Array, periodic: Array, solid: Array,
                near: Array, use_solid: int, kept: Array, kept_moment: Array) -> None:
    """Share of each marker's force that ``spread`` gives to fluid points that keep it, and its
    first moment, per component (``integrals.kept_shares``, for (30), (31)): the interior points
    spread writes, less those ``solid`` (uint8 (3, ny + 2, nz + 2), the points inside the pipe
    wall, used when ``use_solid``; ``near`` uint8 (ny + 2, nz + 2) at the marker's cell decides
    whether the mask is looked at). One index per marker."""
    for ml in range(cuda.grid(1), X.shape[0], cuda.gridsize(1)):
        nx, ny, nz = shape[0], shape[1], shape[2]
        x, y, z = X[ml, 0], X[ml, 1], X[ml, 2]
        check = False
        if use_solid:
            jp, kp = int(math.floor(y / dx)) + 1, int(math.floor(z / dx)) + 1
            jp = (jp - 1) % ny + 1 if periodic[1] else min(max(jp, 1), ny)
            kp = (kp - 1) % nz + 1 if periodic[2] else min(max(kp, 1), nz)
            check = near[jp, kp] != 0
        for c in range(3):
            o0, o1, o2 = origin[c, 0], origin[c, 1], origin[c, 2]
            hx = _last_fluid(nx, o0, periodic[0])
            hy = _last_fluid(ny, o1, periodic[1])
            hz = _last_fluid(nz, o2, periodic[2])
            A, A1 = _axis_share(x, dx, o0, nx, periodic[0], hx)
            B, B1 = _axis_share(y, dx, o1, ny, periodic[1], hy)
            C, C1 = _axis_share(z, dx, o2, nz, periodic[2], hz)
            S, Sy, Sz = B * C, B1 * C, B * C1
            if check:
                mS, mSy, mSz, hit = _mask_share(solid, c, y, z, dx, o1, o2, ny, nz, periodic[1],
                                                periodic[2], hy, hz)
                if hit:
                    S, Sy, Sz = mS, mSy, mSz
            kept[ml, c] = A * S
            kept_moment[ml, c, 0] = A1 * S
            kept_moment[ml, c, 1] = A * Sy
            kept_moment[ml, c, 2] = A * Sz


@cuda.jit
def marker_moments(F: Array, dV: Array, offset: Array, first: Array, kept: Array,
                   kept_moment: Array, force: Array, torque: Array) -> None:
    """IBM integrals per particle p of the forcing the fluid receives (``integrals.
    marker_moments``; kappa_lc = kept[l, c], m_lc = kept_moment[l, c]):

        INT f dV             = sum_l sum_c e_c F_lc dV_l kappa_lc                       (30)
        INT (x - x_c) x f dV = sum_l sum_c ((X_l - x_c) kappa_lc + m_lc) x e_c F_lc dV_l  (31)

    One index per particle, its markers first[p]..first[p+1]-1 summed in the CPU's order."""
    for p in range(cuda.grid(1), first.shape[0] - 1, cuda.gridsize(1)):
        f0 = 0.0
        f1 = 0.0
        f2 = 0.0
        t0 = 0.0
        t1 = 0.0
        t2 = 0.0
        for ml in range(first[p], first[p + 1]):
            g0 = F[ml, 0] * dV[ml] * kept[ml, 0]
            g1 = F[ml, 1] * dV[ml] * kept[ml, 1]
            g2 = F[ml, 2] * dV[ml] * kept[ml, 2]
            rx, ry, rz = offset[ml, 0], offset[ml, 1], offset[ml, 2]
            f0 += g0
            f1 += g1
            f2 += g2
            q0, q1, q2 = F[ml, 0] * dV[ml], F[ml, 1] * dV[ml], F[ml, 2] * dV[ml]
            t0 += ry * g2 + kept_moment[ml, 2, 1] * q2 - rz * g1 - kept_moment[ml, 1, 2] * q1
            t1 += rz * g0 + kept_moment[ml, 0, 2] * q0 - rx * g2 - kept_moment[ml, 2, 0] * q2
            t2 += rx * g1 + kept_moment[ml, 1, 0] * q1 - ry * g0 - kept_moment[ml, 0, 1] * q0
        force[p, 0] = f0
        force[p, 1] = f1
        force[p, 2] = f2
        torque[p, 0] = t0
        torque[p, 1] = t1
        torque[p, 2] = t2


# ---- the fluid inside the spheres (32), (33) -------------------------------------------------
@cuda.jit(device=True)
def _fraction(px: float, py: float, pz: float, R: float, h: float) -> float:
    """Volume fraction of the cube of half-side h at (px, py, pz) from the centre inside the
    sphere of radius R, level-set approximation of Kempe & Frohlich (2012)
    (``integrals._fraction``)."""
    d2 = px * px + py * py + pz * pz
    band = R + 0.8660254037844387 * 2.0 * h
    if d2 >= band * band:
        return 0.0
    inner = R - 0.8660254037844387 * 2.0 * h
    if inner > 0.0 and d2 <= inner * inner:
        return 1.0
    neg = 0.0
    tot = 0.0
    for cx in range(2):
        sx = -h if cx == 0 else h
        for cy in range(2):
            sy = -h if cy == 0 else h
            for cz in range(2):
                sz = -h if cz == 0 else h
                x, y, z = px + sx, py + sy, pz + sz
                phi = math.sqrt(x * x + y * y + z * z) - R
                tot += abs(phi)
                if phi < 0.0:
                    neg -= phi
    if tot == 0.0:
        return 0.0
    return neg / tot


@cuda.jit(device=True)
def _range(xc: float, R: float, dx: float, org: float, n: int, periodic: int) -> tuple[int, int]:
    lo = int(math.floor((xc - R) / dx - org)) - 1
    hi = int(math.ceil((xc + R) / dx - org)) + 1
    if not periodic:
        lo = max(lo, 1)
        hi = min(hi, n)
    return lo, hi


def plane_count(radius_max: float, dx: float) -> int:
    """Planes i an integral kernel thread row must cover for a sphere of radius at most
    ``radius_max``: the span of ``_range``, ceil(2 R / dx) + 3 indices, with one to spare."""
    return int(math.ceil(2.0 * radius_max / dx)) + 4


@cuda.jit
def integrals_planes(u: Array, v: Array, w: Array, pack: Array, radius: Array, dx: float,
                     origin: Array, periodic: Array, partial: Array) -> None:
    """The sums of (32), (33) on one grid plane i of one component c of one particle p
    (``integrals.internal_integrals``, its loop body for one i): partial[p, c, q] =
    (sum u alpha, sum rx u alpha, sum ry u alpha, sum rz u alpha) over the points of plane
    i = ilo + q, alpha the fraction of the point's cell inside the sphere (whole cells of a run
    along z taken without alpha, as on the CPU); zero beyond the sphere's planes. Index t:
    p = t // (3 Q), c = (t // Q) % 3, q = t % Q, Q = partial.shape[2]."""
    n_planes = partial.shape[2]
    for t in range(cuda.grid(1), partial.shape[0] * 3 * n_planes, cuda.gridsize(1)):
        p, c, q = t // (3 * n_planes), (t // n_planes) % 3, t % n_planes
        f = _select(u, v, w, c)
        nx, ny, nz = f.shape[0] - 2, f.shape[1] - 2, f.shape[2] - 2
        o0, o1, o2 = origin[c, 0], origin[c, 1], origin[c, 2]
        xc, yc, zc = pack[p, PACK_POSITION], pack[p, PACK_POSITION + 1], pack[p, PACK_POSITION + 2]
        R = radius[p]
        h = 0.5 * dx
        ilo, ihi = _range(xc, R, dx, o0, nx, periodic[0])
        jlo, jhi = _range(yc, R, dx, o1, ny, periodic[1])
        klo, khi = _range(zc, R, dx, o2, nz, periodic[2])
        band2 = (R + 0.8660254037844387 * dx) ** 2
        inner2 = max(R - 0.8660254037844387 * dx, 0.0) ** 2
        s0 = 0.0
        sx = 0.0
        sy = 0.0
        sz = 0.0
        i = ilo + q
        if i <= ihi:
            rx = (i + o0) * dx - xc
            iw = (i - 1) % nx + 1
            for j in range(jlo, jhi + 1):
                ry = (j + o1) * dx - yc
                r2 = rx * rx + ry * ry
                if r2 >= band2:
                    continue
                jw = (j - 1) % ny + 1
                half = math.sqrt(band2 - r2)
                k0 = max(klo, int(math.ceil((zc - half) / dx - o2)))
                k1 = min(khi, int(math.floor((zc + half) / dx - o2)))
                ka, kb = k1 + 1, k1
                if r2 < inner2:
                    run = math.sqrt(inner2 - r2)
                    ka = max(k0, int(math.ceil((zc - run) / dx - o2)))
                    kb = min(k1, int(math.floor((zc + run) / dx - o2)))
                    if ka > kb:
                        ka, kb = k1 + 1, k1
                t0 = 0.0
                tk = 0.0
                for k in range(ka, kb + 1):
                    kw = k
                    if kw < 1:
                        kw += nz
                    elif kw > nz:
                        kw -= nz
                    val = f[iw, jw, kw]
                    t0 += val
                    tk += k * val
                s0 += t0
                sx += rx * t0
                sy += ry * t0
                sz += dx * tk + (o2 * dx - zc) * t0
                for kk in range(k0, k1 + 1 - (kb + 1 - ka)):
                    k = kk if kk < ka else kk + (kb + 1 - ka)
                    rz = (k + o2) * dx - zc
                    alpha = _fraction(rx, ry, rz, R, h)
                    if alpha == 0.0:
                        continue
                    kw = k
                    if kw < 1:
                        kw += nz
                    elif kw > nz:
                        kw -= nz
                    val = f[iw, jw, kw] * alpha
                    s0 += val
                    sx += rx * val
                    sy += ry * val
                    sz += rz * val
        partial[p, c, q, 0] = s0
        partial[p, c, q, 1] = sx
        partial[p, c, q, 2] = sy
        partial[p, c, q, 3] = sz


@cuda.jit
def integrals_reduce(partial: Array, dx: float, momentum: Array, angular: Array) -> None:
    """Fluid momentum and angular momentum (per unit density) inside each sphere from the plane
    sums of ``integrals_planes``:

        INT u dV             = sum_ijk u_ijk dx^3 alpha_ijk                      (32)
        INT (x - x_c) x u dV = sum_ijk (x_ijk - x_c) x u_ijk dx^3 alpha_ijk      (33)

    One index per particle, planes summed in order."""
    for p in range(cuda.grid(1), partial.shape[0], cuda.gridsize(1)):
        vol = dx * dx * dx
        m0 = 0.0
        m1 = 0.0
        m2 = 0.0
        a0 = 0.0
        a1 = 0.0
        a2 = 0.0
        for c in range(3):
            s0 = 0.0
            sx = 0.0
            sy = 0.0
            sz = 0.0
            for q in range(partial.shape[2]):
                s0 += partial[p, c, q, 0]
                sx += partial[p, c, q, 1]
                sy += partial[p, c, q, 2]
                sz += partial[p, c, q, 3]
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
        momentum[p, 0] = m0
        momentum[p, 1] = m1
        momentum[p, 2] = m2
        angular[p, 0] = a0
        angular[p, 1] = a1
        angular[p, 2] = a2
