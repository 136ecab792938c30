"""Per-particle integrals of the IBM coupling (method.md section 5): the reaction of the marker
forces on each sphere, (30), (31), counting only the share that fluid points keep
(``kept_shares``, ``marker_moments``), and the fluid momentum and angular momentum inside each
sphere, (32), (33) (``internal_integrals``)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange
from numpy.typing import NDArray

from pipebed.engine.ibm.kernels import last_fluid, stencil, wrap
from pipebed.engine.prefetch import prefetch


@njit(inline="always", cache=True)
def _axis_share(x: float, dx: float, org: float, n: int, periodic: int,
                hi: int) -> tuple[float, float]:
    """Along one axis, the sum of the weights that ``spread`` keeps (``stencil(..., 1, hi)``) and
    their first moment sum_d w_d (x_d - x): exactly (1, 0) along a periodic axis, where nothing is
    dropped and the kernel's moment conditions hold."""
    if periodic:
        return 1.0, 0.0
    s = x / dx - org
    c = math.floor(s + 0.5)
    _, _, _, w0, w1, w2 = stencil(x, dx, org, n, periodic, 1, hi)
    return w0 + w1 + w2, ((c - 1.0 - s) * w0 + (c - s) * w1 + (c + 1.0 - s) * w2) * dx


@njit(inline="always", cache=True)
def _mask_share(solid: NDArray[np.bool_], y: float, z: float, dx: float, org: NDArray[np.float64],
                n1: int, n2: int, periodic: NDArray[np.int8], h1: int,
                h2: int) -> tuple[float, float, float, bool]:
    """Cross-section (y, z) share of one component's stencil on the points not ``solid``:
    (S, S_y, S_z) = sum_jk b_j c_k (1, y_j - y, z_k - z) over kept points, and whether any
    weighted point of the stencil is solid (if not, the caller keeps the exact product form)."""
    j0, j1, j2, b0, b1, b2 = stencil(y, dx, org[1], n1, periodic[1], 1, h1)
    k0, k1, k2, c0, c1, c2 = stencil(z, dx, org[2], n2, periodic[2], 1, h2)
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
            hx, hy, hz = (last_fluid(nx, org[0], periodic[0]), last_fluid(ny, org[1], periodic[1]),
                          last_fluid(nz, org[2], periodic[2]))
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


@njit(inline="always", cache=True)
def _stride(n: int) -> int:
    """A step s coprime to n near n / golden ratio: slot -> slot s mod n visits every particle
    once, and any run of consecutive slots (the share of one thread in a ``prange``) samples
    the whole list evenly (a Weyl sequence), so that a list ordered by size (the large spheres
    first) splits into equal work."""
    if n < 3:
        return 1
    s = int(0.6180339887498949 * n)
    while True:
        a, b = s, n
        while b:
            a, b = b, a % b
        if a == 1:
            return s
        s += 1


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
    since the markers ask for the same velocity again every stage). Particles in the order of
    ``_stride``, as in ``internal_integrals``.
    """
    n = first.size - 1
    stride = _stride(n)
    for slot in prange(n):
        p = (slot * stride) % n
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
def _cut_cells(f: NDArray[np.float64], iw: int, jw: int, ka: int, kb: int, rx: float, ry: float,
               zc: float, orgz: float, dx: float, nz: int, R: float,
               h: float) -> tuple[float, float, float, float]:
    """Over the cells k = ka..kb of one grid line along z (consecutive, cut by the surface), the
    cells of side dx centred at (rx, ry, rz) from the sphere centre, rz = (k + orgz) dx - zc:
    sum alpha u and its moments with rx, ry, rz. alpha, the volume fraction of the cell inside
    the sphere of radius R, is the level-set approximation of Kempe & Frohlich (2012),
    alpha = sum_m max(-phi_m, 0) / sum_m |phi_m| over the 8 corners, phi = |x| - R (h = dx / 2).
    Neighbouring cells of the line share four corners, so the level set is evaluated once per
    corner plane: four square roots a cell instead of eight."""
    s0 = sx = sy = sz = 0.0
    if ka > kb:
        return s0, sx, sy, sz
    xm, xp, ym, yp = rx - h, rx + h, ry - h, ry + h
    dmm, dmp, dpm, dpp = xm * xm + ym * ym, xm * xm + yp * yp, xp * xp + ym * ym, xp * xp + yp * yp
    z = (ka + orgz) * dx - zc - h
    z2 = z * z
    p0, p1 = math.sqrt(dmm + z2) - R, math.sqrt(dmp + z2) - R
    p2, p3 = math.sqrt(dpm + z2) - R, math.sqrt(dpp + z2) - R
    for k in range(ka, kb + 1):
        rz = (k + orgz) * dx - zc
        z = rz + h
        z2 = z * z
        q0, q1 = math.sqrt(dmm + z2) - R, math.sqrt(dmp + z2) - R
        q2, q3 = math.sqrt(dpm + z2) - R, math.sqrt(dpp + z2) - R
        tot = (abs(p0) + abs(q0) + abs(p1) + abs(q1) + abs(p2) + abs(q2) + abs(p3) + abs(q3))
        neg = -(min(p0, 0.0) + min(q0, 0.0) + min(p1, 0.0) + min(q1, 0.0) + min(p2, 0.0)
                + min(q2, 0.0) + min(p3, 0.0) + min(q3, 0.0))
        p0, p1, p2, p3 = q0, q1, q2, q3
        if neg == 0.0:
            continue
        kw = k
        if kw < 1:
            kw += nz
        elif kw > nz:
            kw -= nz
        q = f[iw, jw, kw] * (neg / tot)
        s0 += q
        sx += rx * q
        sy += ry * q
        sz += rz * q
    return s0, sx, sy, sz


@njit(inline="always", cache=True)
def _range(xc: float, R: float, dx: float, org: float, n: int, periodic: int) -> tuple[int, int]:
    lo = int(math.floor((xc - R) / dx - org)) - 1
    hi = int(math.ceil((xc + R) / dx - org)) + 1
    if not periodic:
        lo = max(lo, 1)
        hi = min(hi, n)
    return lo, hi


@njit(inline="always", cache=True)
def _prefetch_plane(f: NDArray[np.float64], i: int, rx: float, jlo: int, jhi: int, klo: int,
                    khi: int, yc: float, orgy: float, dx: float, h: float, R2: float) -> None:
    """Cache hints for the grid lines along z of plane i (wrapped index) that the sphere cuts
    (nearest corner across the line inside, as in ``internal_integrals``), one per cache line of
    eight values over k = klo..khi (clamped to 1..nz): the loop then finds the plane's short runs
    in cache instead of waiting on each from memory in turn."""
    ny, nz = f.shape[1] - 2, f.shape[2] - 2
    ka, kb = min(max(klo, 1), nz), min(max(khi, 1), nz)
    for j in range(jlo, jhi + 1):
        ry = (j + orgy) * dx - yc
        if (abs(rx) - h) ** 2 + (abs(ry) - h) ** 2 >= R2:
            continue
        jw = wrap(j, ny)
        for k in range(ka, kb + 1, 8):
            prefetch(f, i, jw, k)
        prefetch(f, i, jw, kb)


@njit(parallel=True, cache=True)
def internal_integrals(u: NDArray[np.float64], v: NDArray[np.float64], w: NDArray[np.float64],
                       centre: NDArray[np.float64], radius: NDArray[np.float64], dx: float,
                       origin: NDArray[np.float64], periodic: NDArray[np.int8],
                       momentum: NDArray[np.float64], angular: NDArray[np.float64]) -> None:
    """Fluid momentum and angular momentum (per unit density) inside each sphere:

        INT u dV             = sum_ijk u_ijk dx^3 alpha_ijk                      (32)
        INT (x - x_c) x u dV = sum_ijk (x_ijk - x_c) x u_ijk dx^3 alpha_ijk      (33)

    each component on its own staggered points, alpha_ijk the fraction of that component's cell
    (the cube of side dx centred on the point) inside the sphere (``_cut_cells``). Along periodic
    axes the indices wrap (x_ijk then stays the unwrapped image next to the sphere); along wall
    axes only interior points 1..n count. On each grid line along z the points whose cell lies
    wholly inside (its farthest corner inside the sphere, alpha = 1) are a run: there the sums
    take sum u and sum k u (z - z_c = (k + org_z) dx - z_c) without evaluating alpha; only the
    cells cut by the surface (nearest corner inside, farthest outside) on either side of the run
    evaluate it, sharing corners along the line.
    The reads are short runs scattered over memory: the lines of the first plane, then while
    each plane is summed those of the next, are hinted to the cache first (``_prefetch_plane``;
    no value changes).
    The particles are visited in the order of ``_stride``, so that the threads get equal work
    when the list is ordered by size.
    """
    h = 0.5 * dx
    vol = dx * dx * dx
    n = centre.shape[0]
    stride = _stride(n)
    for slot in prange(n):
        p = (slot * stride) % n
        R = radius[p]
        m0 = m1 = m2 = a0 = a1 = a2 = 0.0
        for c in range(3):
            f = u if c == 0 else (v if c == 1 else w)
            nx, ny, nz = f.shape[0] - 2, f.shape[1] - 2, f.shape[2] - 2
            org = origin[c]
            ilo, ihi = _range(centre[p, 0], R, dx, org[0], nx, periodic[0])
            jlo, jhi = _range(centre[p, 1], R, dx, org[1], ny, periodic[1])
            klo, khi = _range(centre[p, 2], R, dx, org[2], nz, periodic[2])
            R2 = R * R
            s0 = sx = sy = sz = 0.0
            _prefetch_plane(f, wrap(ilo, nx), (ilo + org[0]) * dx - centre[p, 0], jlo, jhi, klo,
                            khi, centre[p, 1], org[1], dx, h, R2)
            for i in range(ilo, ihi + 1):
                rx = (i + org[0]) * dx - centre[p, 0]
                iw = (i - 1) % nx + 1
                if i < ihi:
                    _prefetch_plane(f, wrap(i + 1, nx), rx + dx, jlo, jhi, klo, khi, centre[p, 1],
                                    org[1], dx, h, R2)
                for j in range(jlo, jhi + 1):
                    ry = (j + org[1]) * dx - centre[p, 1]
                    # squared distance across the line to the nearest and farthest cell corner
                    near2 = (abs(rx) - h) ** 2 + (abs(ry) - h) ** 2
                    if near2 >= R2:
                        continue
                    jw = (j - 1) % ny + 1
                    # alpha > 0 needs a corner inside: |z - z_c| < h + sqrt(R^2 - near2)
                    half = h + math.sqrt(R2 - near2)
                    k0 = max(klo, int(math.ceil((centre[p, 2] - half) / dx - org[2])))
                    k1 = min(khi, int(math.floor((centre[p, 2] + half) / dx - org[2])))
                    ka, kb = k1 + 1, k1  # the run of whole cells, empty unless the row has one
                    far2 = (abs(rx) + h) ** 2 + (abs(ry) + h) ** 2
                    if far2 < R2:
                        # alpha = 1, every corner inside: |z - z_c| <= sqrt(R^2 - far2) - h
                        run = math.sqrt(R2 - far2) - h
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
                    # the cells cut by the surface: before the run and after it
                    zc = centre[p, 2]
                    q0, qx, qy, qz = _cut_cells(f, iw, jw, k0, ka - 1, rx, ry, zc, org[2], dx,
                                                nz, R, h)
                    s0 += q0
                    sx += qx
                    sy += qy
                    sz += qz
                    q0, qx, qy, qz = _cut_cells(f, iw, jw, kb + 1, k1, rx, ry, zc, org[2], dx,
                                                nz, R, h)
                    s0 += q0
                    sx += qx
                    sy += qy
                    sz += qz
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
