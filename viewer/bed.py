"""The bed: which particles rest in it, its surface, and the cross-section maps."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from pipebed.engine.domain import Domain
from pipebed.viewer.geometry import FloatArray, colormap

#: Bed particles: streamwise speed below this fraction of the reference velocity.
BED_SPEED_FRACTION = 0.1
#: Solid volume fraction above which a cell counts as part of the bed (bed surface).
BED_CONCENTRATION = 0.2
#: Most columns along x, across y and slabs along z of the bed-surface grid.
SURFACE_BINS = (64, 32, 96)


def bed_mask(u_x: npt.ArrayLike, u_ref: float, fraction: float = BED_SPEED_FRACTION) -> np.ndarray:
    """Bed particles: streamwise speed |u_x| below ``fraction`` of the reference velocity."""
    return np.abs(np.asarray(u_x, dtype=np.float64)) < fraction * u_ref


def all_at_rest(velocity: npt.ArrayLike) -> bool:
    """Every particle exactly at rest: the initial state of a run (t = 0), where slowness says
    nothing about a bed, so that no particle is marked."""
    return not np.any(np.asarray(velocity))


def _cap_volume(h: FloatArray, r: FloatArray) -> FloatArray:
    """Volume of the part of a sphere of radius r below a plane at height h above its bottom."""
    h = np.clip(h, 0.0, 2.0 * r)
    return np.pi * h * h * (3.0 * r - h) / 3.0


@dataclass
class BedSurface:
    """Height of the top of the bed on a grid of (x, y) columns, in metres."""

    x: FloatArray
    y: FloatArray
    height: FloatArray
    has_bed: npt.NDArray[np.bool_]


def bed_surface(
    positions: FloatArray,
    radii: FloatArray,
    domain: Domain,
    d_ref: float,
    threshold: float = BED_CONCENTRATION,
) -> BedSurface:
    """Height of the top of the bed per (x, y) column, from the local solid concentration.

    Columns are ``2 d`` along x and ``d`` across y (d the largest particle diameter), cut in
    slabs of ``d / 4`` along z, but at most ``SURFACE_BINS`` (64, 32, 96) of them so that the
    cost stays bounded for many small particles. Each particle's volume goes to the slabs it
    spans (sphere caps); the concentration is the solid volume over the fluid volume of the
    cell (inside the pipe), smoothed over four slabs along z. The bed is the run of cells,
    starting within one diameter of the bottom wall, where the concentration is at least
    ``threshold``; its top is the bed height. A column without such a run keeps the wall
    height and ``has_bed`` False.
    """
    cols = _Columns.of(domain, d_ref)
    conc = _concentration(positions, radii, domain, cols)
    # Moving average over four slabs (k - 2 ... k + 1).
    nx, ny, nz = conc.shape
    padded = np.pad(conc, ((0, 0), (0, 0), (2, 2)))
    csum = np.concatenate([np.zeros((nx, ny, 1)), np.cumsum(padded, axis=2)], axis=2)
    dense = (csum[:, :, 4:] - csum[:, :, :-4])[:, :, :nz] / 4.0 >= threshold
    return _top_of_bed(dense, domain, cols, d_ref)


@dataclass(frozen=True)
class _Columns:
    """The bed-surface grid: ``n`` columns along x and y and slabs along z, of sizes ``h``,
    from the corner (``y_lo``, ``z_lo``) of the fluid's cross-section."""

    n: tuple[int, int, int]
    h: tuple[float, float, float]
    y_lo: float
    z_lo: float

    @classmethod
    def of(cls, domain: Domain, d_ref: float) -> _Columns:
        lx = float(domain.lengths[0])
        if domain.kind == "pipe" and domain.diameter is not None:
            r_pipe = 0.5 * domain.diameter
            yc, zc = domain.centre
            y_lo, y_hi, z_lo, z_hi = yc - r_pipe, yc + r_pipe, zc - r_pipe, zc + r_pipe
        else:
            y_lo, y_hi = 0.0, float(domain.lengths[1])
            z_lo, z_hi = 0.0, float(domain.lengths[2])
        bx, by, bz = SURFACE_BINS
        nx = max(1, min(bx, int(round(lx / (2.0 * d_ref)))))
        ny = max(1, min(by, int(round((y_hi - y_lo) / d_ref))))
        dz = max(0.25 * d_ref, (z_hi - z_lo) / bz)
        nz = max(1, int(math.ceil((z_hi - z_lo) / dz)))
        return cls((nx, ny, nz), (lx / nx, (y_hi - y_lo) / ny, dz), y_lo, z_lo)

    def centres(self, axis: int) -> FloatArray:
        """The cell centres along y (1) or z (2)."""
        lo = self.y_lo if axis == 1 else self.z_lo
        return lo + (np.arange(self.n[axis]) + 0.5) * self.h[axis]


def _concentration(positions: FloatArray, radii: FloatArray, domain: Domain,
                   cols: _Columns) -> FloatArray:
    """Solid volume over fluid volume of each (x, y, z) cell: each particle's volume goes to
    the slabs it spans (sphere caps); a cell almost outside the fluid counts 0."""
    (nx, ny, nz), (hx, hy, dz) = cols.n, cols.h
    y_lo, z_lo = cols.y_lo, cols.z_lo
    # Fraction of each (y, z) cell inside the fluid, by sub-sampling.
    sub = (np.arange(6) + 0.5) / 6.0
    ys = y_lo + (np.arange(ny)[:, None] + sub[None, :]) * hy
    zs = z_lo + (np.arange(nz)[:, None] + sub[None, :]) * dz
    if domain.kind == "pipe" and domain.diameter is not None:
        yc, zc = domain.centre
        inside = ((ys[:, None, :, None] - yc) ** 2 + (zs[None, :, None, :] - zc) ** 2
                  <= (0.5 * domain.diameter) ** 2)
        fluid_frac = inside.mean(axis=(2, 3))
    else:
        fluid_frac = np.ones((ny, nz))
    fluid_vol = fluid_frac * hx * hy * dz

    solid = np.zeros(nx * ny * nz)
    if len(positions):
        lx = float(domain.lengths[0])
        ix = np.floor(np.mod(positions[:, 0], lx) / hx).astype(np.int64) % nx
        iy = np.clip(np.floor((positions[:, 1] - y_lo) / hy).astype(np.int64), 0, ny - 1)
        bottom = positions[:, 2] - radii
        k0 = np.floor((bottom - z_lo) / dz).astype(np.int64)
        span = int(math.ceil(2.0 * float(np.max(radii)) / dz)) + 1
        for k in range(span):
            kk = k0 + k
            lo = z_lo + kk * dz - bottom
            vol = _cap_volume(lo + dz, radii) - _cap_volume(lo, radii)
            ok = (kk >= 0) & (kk < nz) & (vol > 0)
            cell = (ix[ok] * ny + iy[ok]) * nz + kk[ok]
            solid += np.bincount(cell, weights=vol[ok], minlength=solid.size)
    solid = solid.reshape(nx, ny, nz)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(fluid_vol > 0.05 * hx * hy * dz, solid / fluid_vol, 0.0)


def _top_of_bed(dense: npt.NDArray[np.bool_], domain: Domain, cols: _Columns,
                d_ref: float) -> BedSurface:
    """The top of the dense run that starts within one diameter of the bottom wall, per
    column (the wall height, and ``has_bed`` False, where there is none)."""
    nz = cols.n[2]
    yb, zb = cols.centres(1), cols.centres(2)
    # top[..., k]: the highest slab of the dense run through slab k (k itself if not dense).
    top = np.broadcast_to(np.arange(nz), dense.shape).copy()
    for k in range(nz - 2, -1, -1):
        run = dense[:, :, k] & dense[:, :, k + 1]
        top[:, :, k] = np.where(run, top[:, :, k + 1], k)
    floor = domain.bottom(yb)
    start = np.searchsorted(zb, floor)
    reach = np.searchsorted(zb, floor + d_ref)
    k_idx = np.arange(nz)
    window = (k_idx[None, :] >= start[:, None]) & (k_idx[None, :] <= reach[:, None])
    hits = dense & window[None, :, :]
    has_bed = hits.any(axis=2)
    first = np.argmax(hits, axis=2)
    k_top = np.take_along_axis(top, first[:, :, None], axis=2)[:, :, 0]
    height = np.where(has_bed, zb[k_top] + 0.5 * cols.h[2], floor[None, :])
    xb = (np.arange(cols.n[0]) + 0.5) * cols.h[0]
    return BedSurface(x=xb, y=yb, height=height, has_bed=has_bed)


def surface_mesh(surface: BedSurface, period: float | None) -> tuple[np.ndarray, np.ndarray]:
    """Triangle mesh of a bed surface; with a period the first column is repeated at x + period.

    Only the quads with a bed at one of their corners at least are kept.
    """
    x, h, has = surface.x, surface.height, surface.has_bed
    if period is not None:
        x = np.append(x, x[0] + period)
        h = np.concatenate([h, h[:1]], axis=0)
        has = np.concatenate([has, has[:1]], axis=0)
    nx, ny = h.shape
    gx, gy = np.meshgrid(x, surface.y, indexing="ij")
    verts = np.stack([gx, gy, h], axis=-1).reshape(-1, 3)
    idx = np.arange(nx * ny).reshape(nx, ny)
    a, b = idx[:-1, :-1], idx[1:, :-1]
    c, d = idx[1:, 1:], idx[:-1, 1:]
    keep = (has[:-1, :-1] | has[1:, :-1] | has[1:, 1:] | has[:-1, 1:]).ravel()
    quads = np.stack([a.ravel(), b.ravel(), c.ravel(), d.ravel()], axis=1)[keep]
    faces = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    return verts.astype(np.float32), faces.astype(np.uint32)


def concentration_image(
    conc: FloatArray, vmax: float, pixels: int = 180, mask: npt.NDArray[np.bool_] | None = None
) -> np.ndarray:
    """RGB image of a cross-section map (y, z): y to the right, z up, viridis, grey outside."""
    rgb = colormap(conc.T[::-1], 0.0, vmax)
    if mask is not None:
        rgb[~mask.T[::-1]] = (235, 235, 235)
    scale = max(1, pixels // max(conc.shape))
    return np.repeat(np.repeat(rgb, scale, axis=0), scale, axis=1)
