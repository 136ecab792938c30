"""3D monitor of a pipebed result store (viser).

One :class:`StoreViewer` serves one store (a local path or a store URL of the job server) on its
own viser server and port: ``pipebed view`` on the port it is given, the job server on a free
port of 127.0.0.1 that it proxies behind its token (``server.routes.view``). A path where no
store is raises ``FileNotFoundError`` at once; a store folder not written yet is waited for.

It draws the pipe (or the box walls), the particles as instanced spheres at their true size, the
bed (slow particles, none in a frame where all are at rest, and the bed surface), and a panel
with the time controls, t*, the Shields numbers, the mean streamwise velocity per species and
the cross-section concentration maps. In live mode it re-reads the store's array shapes every
``poll_interval`` seconds and shows new frames as they appear. On open the camera frames all
that is drawn, periodic images included.

Everything is drawn in units of the reference length D (the pipe diameter, or the largest
species' diameter where there is no pipe), so that the camera's clipping planes suit any scene.
"""

from __future__ import annotations

import html
import logging
import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import viser
import viser.uplot
import zarr
import zarr.errors
import zarr.storage
from pipebed.engine.series import MEAN_VELOCITY
from pipebed.engine.store import read_attrs

FloatArray = npt.NDArray[np.float64]
log = logging.getLogger("pipebed.viewer")

#: Fixed species palette (RGB), in the order of the scene's species list.
PALETTE: tuple[tuple[int, int, int], ...] = (
    (235, 120, 20),
    (40, 110, 210),
    (40, 165, 60),
    (205, 40, 40),
    (150, 90, 195),
    (140, 86, 75),
    (225, 110, 185),
    (125, 125, 125),
    (190, 190, 35),
    (25, 190, 205),
)

#: Anchors of the viridis colour map at 0, 1/8, ..., 1.
_VIRIDIS = np.array(
    [
        (68, 1, 84),
        (71, 45, 123),
        (59, 82, 139),
        (44, 114, 142),
        (33, 145, 140),
        (40, 174, 128),
        (94, 201, 98),
        (173, 220, 48),
        (253, 231, 37),
    ],
    dtype=np.float64,
)

#: Bed particles: streamwise speed below this fraction of the reference velocity.
BED_SPEED_FRACTION = 0.1
#: Solid volume fraction above which a cell counts as part of the bed (bed surface).
BED_CONCENTRATION = 0.2
#: Most columns along x, across y and slabs along z of the bed-surface grid.
SURFACE_BINS = (64, 32, 96)
#: Upper end of the speed colour map, in units of the reference velocity.
SPEED_RANGE = 1.5

#: Most bytes of frames (positions and velocities) the reader keeps from its last chunk.
BLOCK_CACHE_BYTES = 256 * 2**20

#: Vertical field of view of the camera (radians).
CAMERA_FOV = math.radians(50.0)
#: Width over height of the part of the page the scene is framed in: a wide browser window
#: less the floating control panel on the right.
VIEW_ASPECT = 1.2

PIPE_COLOUR = (150, 175, 200)
BED_SURFACE_COLOUR = (200, 165, 95)
_BED_GREY = np.array([55.0, 55.0, 55.0])

# Arrays that name a missing node or an unreadable key: treated as "not there yet".
_MISSING = (KeyError, FileNotFoundError, zarr.errors.BaseZarrError)


def colormap(values: npt.ArrayLike, vmin: float = 0.0, vmax: float = 1.0) -> np.ndarray:
    """Map values to viridis colours (uint8 RGB), clipping to [vmin, vmax]."""
    v = np.asarray(values, dtype=np.float64)
    span = vmax - vmin if vmax > vmin else 1.0
    s = np.clip((v - vmin) / span, 0.0, 1.0) * (len(_VIRIDIS) - 1)
    s = np.nan_to_num(s)
    i = np.minimum(s.astype(np.int64), len(_VIRIDIS) - 2)
    f = (s - i)[..., None]
    rgb = _VIRIDIS[i] * (1.0 - f) + _VIRIDIS[i + 1] * f
    return np.round(rgb).astype(np.uint8)


def species_colour(index: int) -> tuple[int, int, int]:
    """The palette colour of species ``index``."""
    return PALETTE[index % len(PALETTE)]


def bed_colour(colour: npt.ArrayLike) -> np.ndarray:
    """Darker, desaturated version of a colour, for bed particles."""
    return np.round(0.45 * np.asarray(colour, dtype=np.float64) + 0.55 * _BED_GREY)


@dataclass
class Domain:
    """Geometry of the flow domain, in metres."""

    kind: str
    lengths: FloatArray
    pipe_diameter: float | None = None
    centre: FloatArray | None = None
    walls: tuple[str, ...] = ()

    @property
    def periodic_x(self) -> bool:
        """Whether the domain is periodic along x (the streamwise direction)."""
        return self.kind != "box" or not ({"x-", "x+"} & set(self.walls))

    @property
    def axis(self) -> FloatArray:
        """(y, z) of the pipe axis, or of the box centre."""
        if self.centre is not None:
            return self.centre
        return 0.5 * self.lengths[1:]

    def floor(self, y: FloatArray) -> FloatArray:
        """Height of the bottom wall at the given y (the pipe's lowest point across y)."""
        if self.kind == "pipe" and self.pipe_diameter is not None:
            r = 0.5 * self.pipe_diameter
            yc, zc = self.axis
            return zc - np.sqrt(np.clip(r * r - (y - yc) ** 2, 0.0, None))
        return np.zeros_like(y)


def _first(mapping: dict[str, Any], *keys: str) -> Any:
    for key in keys:
        if mapping.get(key) is not None:
            return mapping[key]
    return None


def domain_from_attrs(attrs: dict[str, Any]) -> Domain:
    """The domain from the store's root attributes (``domain``, falling back to the scene)."""
    dom = attrs.get("domain") or {}
    scene_dom = (attrs.get("scene") or {}).get("domain") or {}
    kind = str(_first(dom, "kind") or _first(scene_dom, "kind") or "periodic")
    diameter = _first(dom, "pipe_diameter", "diameter") or _first(scene_dom, "diameter")
    lengths = _first(dom, "lengths", "size", "box_size", "extent")
    if lengths is None and kind == "pipe":
        width = _first(scene_dom, "box_width") or 1.2 * float(diameter)
        lengths = [_first(dom, "length") or scene_dom["length"], width, width]
    if lengths is None:
        lengths = _first(scene_dom, "size") or [1.0, 1.0, 1.0]
    centre = _first(dom, "centre", "center", "pipe_centre", "pipe_center", "axis")
    if centre is not None:
        centre = np.asarray(centre, dtype=np.float64)[-2:]
    walls = _first(dom, "walls") or _first(scene_dom, "walls") or ()
    return Domain(
        kind=kind,
        lengths=np.asarray(lengths, dtype=np.float64),
        pipe_diameter=float(diameter) if kind == "pipe" and diameter else None,
        centre=centre,
        walls=tuple(walls),
    )


@dataclass
class SpeciesInfo:
    """One particle species as the viewer needs it."""

    index: int
    name: str
    diameter: float
    density: float
    colour: tuple[int, int, int]


def species_from_attrs(attrs: dict[str, Any]) -> list[SpeciesInfo]:
    """Species from the scene (names also from the ``species`` root attribute)."""
    scene_species = (attrs.get("scene") or {}).get("species") or []
    names = attrs.get("species") or [
        s.get("name", f"species {i}") for i, s in enumerate(scene_species)
    ]
    by_name = {s.get("name"): s for s in scene_species}
    out = []
    for i, name in enumerate(names):
        name = name if isinstance(name, str) else str(name.get("name", i))
        spec = by_name.get(name, scene_species[i] if i < len(scene_species) else {})
        out.append(
            SpeciesInfo(
                index=i,
                name=name,
                diameter=float(spec.get("diameter", 0.0)),
                density=float(spec.get("density", 0.0)),
                colour=species_colour(i),
            )
        )
    return out


def bulk_velocity(attrs: dict[str, Any]) -> float:
    """The scene's ``flow.bulk_velocity`` (0 for fluid at rest)."""
    flow = (attrs.get("scene") or {}).get("flow") or {}
    return float(flow.get("bulk_velocity") or 0.0)


def reference_length(domain: Domain, species: list[SpeciesInfo]) -> float:
    """D: the pipe diameter, or the largest species' diameter where there is no pipe."""
    if domain.pipe_diameter:
        return domain.pipe_diameter
    diameters = [s.diameter for s in species if s.diameter > 0]
    return max(diameters) if diameters else float(np.max(domain.lengths))


def reference_velocity(attrs: dict[str, Any], species: list[SpeciesInfo]) -> float:
    """Velocity scale of the bed threshold: U_b, or the gravitational scale without a flow.

    Without a flow the scale is sqrt((rho_p / rho_f - 1) |g| d) of the largest species.
    """
    ub = bulk_velocity(attrs)
    if ub > 0:
        return ub
    scene = attrs.get("scene") or {}
    g = float(np.linalg.norm(scene.get("gravity", (0.0, 0.0, -9.81))))
    rho_f = float((scene.get("fluid") or {}).get("density", 1000.0))
    big = max(species, key=lambda s: s.diameter, default=None)
    if big is None or g == 0 or big.density <= rho_f:
        return 1.0
    return math.sqrt((big.density / rho_f - 1.0) * g * big.diameter)


def shields_numbers(
    attrs: dict[str, Any], species: list[SpeciesInfo], length: float
) -> dict[str, float]:
    """Shields number per species: from the root attribute ``derived``, else computed.

    theta = 8 mu U_b / D / ((rho_p - rho_f) |g| d), the laminar wall shear stress over the
    particles' apparent weight per area.
    """
    derived = attrs.get("derived") or {}
    given = (
        _first(derived, "shields", "shields_numbers", "shields_number")
        if isinstance(derived, dict)
        else None
    )
    if isinstance(given, list | tuple) and len(given) == len(species):
        given = {s.name: v for s, v in zip(species, given, strict=True)}
    if isinstance(given, dict):
        return {
            s.name: float(given[s.name])
            for s in species
            if isinstance(given.get(s.name), int | float)
        }
    scene = attrs.get("scene") or {}
    fluid = scene.get("fluid") or {}
    rho_f = float(fluid.get("density", 1000.0))
    mu = rho_f * float(fluid.get("kinematic_viscosity", 1.0e-6))
    g = float(np.linalg.norm(scene.get("gravity", (0.0, 0.0, -9.81))))
    ub = bulk_velocity(attrs)
    out = {}
    for s in species:
        weight = (s.density - rho_f) * g * s.diameter
        if ub > 0 and weight > 0:
            out[s.name] = 8.0 * mu * ub / length / weight
    return out


def _sphere_mesh(subdivisions: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Unit icosphere: vertices (V, 3) and faces (F, 3)."""
    t = (1.0 + math.sqrt(5.0)) / 2.0
    verts = [
        (-1, t, 0),
        (1, t, 0),
        (-1, -t, 0),
        (1, -t, 0),
        (0, -1, t),
        (0, 1, t),
        (0, -1, -t),
        (0, 1, -t),
        (t, 0, -1),
        (t, 0, 1),
        (-t, 0, -1),
        (-t, 0, 1),
    ]
    faces = [
        (0, 11, 5),
        (0, 5, 1),
        (0, 1, 7),
        (0, 7, 10),
        (0, 10, 11),
        (1, 5, 9),
        (5, 11, 4),
        (11, 10, 2),
        (10, 7, 6),
        (7, 1, 8),
        (3, 9, 4),
        (3, 4, 2),
        (3, 2, 6),
        (3, 6, 8),
        (3, 8, 9),
        (4, 9, 5),
        (2, 4, 11),
        (6, 2, 10),
        (8, 6, 7),
        (9, 8, 1),
    ]
    v = [np.asarray(p, dtype=np.float64) / np.linalg.norm(p) for p in verts]
    for _ in range(subdivisions):
        cache: dict[tuple[int, int], int] = {}
        new_faces = []
        for a, b, c in faces:
            mids = []
            for e0, e1 in ((a, b), (b, c), (c, a)):
                key = (min(e0, e1), max(e0, e1))
                if key not in cache:
                    m = v[e0] + v[e1]
                    v.append(m / np.linalg.norm(m))
                    cache[key] = len(v) - 1
                mids.append(cache[key])
            ab, bc, ca = mids
            new_faces += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        faces = new_faces
    return np.array(v, dtype=np.float32), np.array(faces, dtype=np.uint32)


def pipe_mesh(
    length: float, radius: float, centre: npt.ArrayLike, segments: int = 64
) -> tuple[np.ndarray, np.ndarray]:
    """Open cylinder along x from 0 to ``length`` around (y, z) = ``centre``."""
    yc, zc = np.asarray(centre, dtype=np.float64)
    phi = np.linspace(0.0, 2.0 * np.pi, segments, endpoint=False)
    ring = np.stack([yc + radius * np.cos(phi), zc + radius * np.sin(phi)], axis=1)
    verts = np.concatenate(
        [
            np.column_stack([np.zeros(segments), ring]),
            np.column_stack([np.full(segments, length), ring]),
        ]
    )
    i = np.arange(segments)
    j = (i + 1) % segments
    faces = np.concatenate(
        [np.stack([i, j, i + segments], 1), np.stack([j, j + segments, i + segments], 1)]
    )
    return verts.astype(np.float32), faces.astype(np.uint32)


def box_wall_meshes(
    lengths: npt.ArrayLike, walls: tuple[str, ...]
) -> list[tuple[np.ndarray, np.ndarray]]:
    """One quad (vertices, faces) per no-slip wall face of the box [0, L]."""
    lx, ly, lz = np.asarray(lengths, dtype=np.float64)
    corners = np.array(
        [[x, y, z] for x in (0.0, lx) for y in (0.0, ly) for z in (0.0, lz)], dtype=np.float32
    )
    axis = {"x": 0, "y": 1, "z": 2}
    out = []
    for wall in walls:
        a, side = axis[wall[0]], wall[1]
        value = 0.0 if side == "-" else float(np.asarray(lengths)[a])
        idx = [k for k in range(8) if corners[k, a] == value]
        quad = corners[idx]
        # Order the four corners around the face.
        others = [b for b in range(3) if b != a]
        centre = quad.mean(axis=0)
        ang = np.arctan2(
            quad[:, others[1]] - centre[others[1]], quad[:, others[0]] - centre[others[0]]
        )
        quad = quad[np.argsort(ang)]
        out.append((quad, np.array([[0, 1, 2], [0, 2, 3]], dtype=np.uint32)))
    return out


def box_edges(lengths: npt.ArrayLike) -> np.ndarray:
    """The twelve edges of the box [0, L] as line segments (12, 2, 3)."""
    lx, ly, lz = np.asarray(lengths, dtype=np.float64)
    c = np.array([[x, y, z] for x in (0.0, lx) for y in (0.0, ly) for z in (0.0, lz)])
    segs = [
        (c[a], c[b])
        for a in range(8)
        for b in range(a + 1, 8)
        if np.count_nonzero(c[a] != c[b]) == 1
    ]
    return np.array(segs, dtype=np.float32)


def fit_distance(
    corners: FloatArray,
    look_at: FloatArray,
    direction: FloatArray,
    fov: float = CAMERA_FOV,
    aspect: float = VIEW_ASPECT,
    margin: float = 1.08,
) -> float:
    """Distance from ``look_at`` along ``direction`` (unit, towards the camera) at which every
    corner lies inside the view: vertical field of view ``fov``, width ``aspect`` x height.

    A point q (relative to ``look_at``) is at depth dist - q.d; it fits while its sideways and
    upward offsets over that depth stay within the tangents of the half-angles.
    """
    d = np.asarray(direction, dtype=np.float64)
    up = np.array([0.0, 0.0, 1.0])
    right = np.cross(-d, up)
    if np.linalg.norm(right) < 1e-9:
        right = np.array([1.0, 0.0, 0.0])
    right /= np.linalg.norm(right)
    upward = np.cross(right, -d)
    q = np.asarray(corners, dtype=np.float64) - np.asarray(look_at, dtype=np.float64)
    tan_v = math.tan(0.5 * fov)
    tan_h = aspect * tan_v
    need = q @ d + np.maximum(np.abs(q @ right) / tan_h, np.abs(q @ upward) / tan_v)
    return margin * float(np.max(need))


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
    lx = float(domain.lengths[0])
    if domain.kind == "pipe" and domain.pipe_diameter is not None:
        r_pipe = 0.5 * domain.pipe_diameter
        yc, zc = domain.axis
        y_lo, y_hi, z_lo, z_hi = yc - r_pipe, yc + r_pipe, zc - r_pipe, zc + r_pipe
    else:
        y_lo, y_hi, z_lo, z_hi = 0.0, float(domain.lengths[1]), 0.0, float(domain.lengths[2])
    bx, by, bz = SURFACE_BINS
    nx = max(1, min(bx, int(round(lx / (2.0 * d_ref)))))
    ny = max(1, min(by, int(round((y_hi - y_lo) / d_ref))))
    dz = max(0.25 * d_ref, (z_hi - z_lo) / bz)
    nz = max(1, int(math.ceil((z_hi - z_lo) / dz)))
    hx, hy = lx / nx, (y_hi - y_lo) / ny
    yb = y_lo + (np.arange(ny) + 0.5) * hy
    zb = z_lo + (np.arange(nz) + 0.5) * dz

    # Fraction of each (y, z) cell inside the fluid, by sub-sampling.
    sub = (np.arange(6) + 0.5) / 6.0
    ys = y_lo + (np.arange(ny)[:, None] + sub[None, :]) * hy
    zs = z_lo + (np.arange(nz)[:, None] + sub[None, :]) * dz
    if domain.kind == "pipe" and domain.pipe_diameter is not None:
        inside = (ys[:, None, :, None] - yc) ** 2 + (zs[None, :, None, :] - zc) ** 2 <= r_pipe**2
        fluid_frac = inside.mean(axis=(2, 3))
    else:
        fluid_frac = np.ones((ny, nz))
    fluid_vol = fluid_frac * hx * hy * dz

    solid = np.zeros(nx * ny * nz)
    if len(positions):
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
        conc = np.where(fluid_vol > 0.05 * hx * hy * dz, solid / fluid_vol, 0.0)
    # Moving average over four slabs (k - 2 ... k + 1).
    padded = np.pad(conc, ((0, 0), (0, 0), (2, 2)))
    csum = np.concatenate([np.zeros((nx, ny, 1)), np.cumsum(padded, axis=2)], axis=2)
    dense = (csum[:, :, 4:] - csum[:, :, :-4])[:, :, :nz] / 4.0 >= threshold

    # top[..., k]: the highest slab of the dense run through slab k (k itself if not dense).
    top = np.broadcast_to(np.arange(nz), dense.shape).copy()
    for k in range(nz - 2, -1, -1):
        run = dense[:, :, k] & dense[:, :, k + 1]
        top[:, :, k] = np.where(run, top[:, :, k + 1], k)
    floor = domain.floor(yb)
    start = np.searchsorted(zb, floor)
    reach = np.searchsorted(zb, floor + d_ref)
    k_idx = np.arange(nz)
    window = (k_idx[None, :] >= start[:, None]) & (k_idx[None, :] <= reach[:, None])
    hits = dense & window[None, :, :]
    has_bed = hits.any(axis=2)
    first = np.argmax(hits, axis=2)
    k_top = np.take_along_axis(top, first[:, :, None], axis=2)[:, :, 0]
    height = np.where(has_bed, zb[k_top] + 0.5 * dz, floor[None, :])
    xb = (np.arange(nx) + 0.5) * hx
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


def _gradient_html(vmax: float, label: str) -> str:
    stops = ", ".join(f"rgb{tuple(int(c) for c in rgb)}" for rgb in _VIRIDIS)
    return (
        f"<div style='font-size:0.8em'>{html.escape(label)}"
        f"<div style='height:12px;background:linear-gradient(to right, {stops})'></div>"
        f"<div style='display:flex;justify-content:space-between'><span>0</span>"
        f"<span>{vmax / 2:.2g}</span><span>{vmax:.2g}</span></div></div>"
    )


def _open_store(store: str | Path, token: str | None) -> zarr.abc.store.Store:
    """A read-only zarr store for a local path or an HTTP(S) URL (bearer token as a header)."""
    text = str(store)
    if text.startswith(("http://", "https://")):
        options: dict[str, Any] = {}
        if token:
            options["headers"] = {"Authorization": f"Bearer {token}"}
        return zarr.storage.FsspecStore.from_url(
            text.rstrip("/"), storage_options=options, read_only=True
        )
    return zarr.storage.LocalStore(Path(text), read_only=True)


class StoreReader:
    """Reads a result store as it grows: root attributes, frames, series and maps.

    Array shapes are re-read on :meth:`refresh` (metadata only); the frame count is the least
    of the lengths of ``time`` and ``particles/position`` so that a frame being written is not
    shown before its time stamp is.
    """

    def __init__(self, store: str | Path, token: str | None = None) -> None:
        self.location = str(store)
        if not self.location.startswith(("http://", "https://")) and not Path(store).is_dir():
            raise FileNotFoundError(f"no result store at {self.location}")
        self._store = _open_store(store, token)
        self._lock = threading.RLock()
        self.attrs: dict[str, Any] = {}
        self.n_frames = 0
        self.n_particles = 0
        self.diameter: FloatArray = np.zeros(0)
        self.species_id: npt.NDArray[np.int64] = np.zeros(0, dtype=np.int64)
        self._arrays: dict[str, zarr.Array | None] = {}
        self._block: tuple[int, int, np.ndarray, np.ndarray] | None = None
        self.refresh()
        if not self.attrs and self.location.startswith(("http://", "https://")):
            raise FileNotFoundError(f"no result store at {self.location} (not there yet?)")

    def _array(self, path: str) -> zarr.Array | None:
        try:
            arr = zarr.open_array(self._store, path=path, mode="r", zarr_format=3)
        except _MISSING:
            return None
        return arr if isinstance(arr, zarr.Array) else None

    def refresh(self) -> bool:
        """Re-read the root attributes and the array shapes; True if the frame count changed."""
        with self._lock:
            try:
                root = zarr.open_group(self._store, mode="r", zarr_format=3, use_consolidated=False)
                self.attrs = read_attrs(root)
            except _MISSING:
                self.attrs = {}
            for name in ("time", "step", "particles/position", "particles/velocity"):
                self._arrays[name] = self._array(name)
            if len(self.diameter) == 0:
                diameter = self._array("particles/diameter")
                species = self._array("particles/species")
                if diameter is not None and species is not None and diameter.shape[0]:
                    self.diameter = np.asarray(diameter[:], dtype=np.float64)
                    self.species_id = np.asarray(species[:], dtype=np.int64)
                    self.n_particles = len(self.diameter)
            lengths = [
                a.shape[0]
                for k, a in self._arrays.items()
                if a is not None and k in ("time", "particles/position")
            ]
            n = min(lengths) if len(lengths) == 2 and self.n_particles else 0
            changed = n != self.n_frames
            if n < self.n_frames:  # truncated (a resumed run): cached frames may be stale
                self._block = None
            self.n_frames = n
            return changed

    @property
    def status(self) -> str:
        """The store's ``status`` attribute (``running``, ``finished``, ``failed``) or ''."""
        return str(self.attrs.get("status", ""))

    def _value(self, name: str, frame: int) -> Any:
        arr = self._arrays.get(name)
        if arr is None or frame >= arr.shape[0]:
            return None
        return arr[frame]

    def time(self, frame: int) -> float:
        """Simulated time of a frame (s)."""
        with self._lock:
            value = self._value("time", frame)
        return float(value) if value is not None else float("nan")

    def step(self, frame: int) -> int | None:
        """Step number of a frame, if the store holds ``step``."""
        with self._lock:
            value = self._value("step", frame)
        return int(value) if value is not None else None

    def frame(self, frame: int) -> tuple[FloatArray, FloatArray]:
        """Positions and velocities (n_p, 3) of a frame (velocities zero if absent).

        A store chunks several frames together (the engine: 64), and zarr decodes whole chunks,
        so the frames of the chunk read last are kept, as float32 (up to ``BLOCK_CACHE_BYTES``):
        playing through a chunk reads it once.
        """
        with self._lock:
            block = self._block
            if block is None or not block[0] <= frame < block[1]:
                block = self._read_block(frame)
            start, _, pos, vel = block
            return (
                pos[frame - start].astype(np.float64),
                vel[frame - start].astype(np.float64),
            )

    def _read_block(self, frame: int) -> tuple[int, int, np.ndarray, np.ndarray]:
        pos_arr = self._arrays["particles/position"]
        vel_arr = self._arrays.get("particles/velocity")
        assert pos_arr is not None
        size = pos_arr.chunks[0]
        start = frame - frame % size
        stop = min(start + size, self.n_frames)
        if (stop - start) * 2 * 4 * self.n_particles * 3 > BLOCK_CACHE_BYTES:
            start, stop = frame, frame + 1
        pos = np.asarray(pos_arr[start:stop], dtype=np.float32)
        vel = (
            np.zeros_like(pos)
            if vel_arr is None or vel_arr.shape[0] < stop
            else np.asarray(vel_arr[start:stop], dtype=np.float32)
        )
        self._block = (start, stop, pos, vel)
        return self._block

    def times(self) -> FloatArray:
        """All frame times (s)."""
        with self._lock:
            arr = self._arrays.get("time")
            return (
                np.asarray(arr[: self.n_frames], dtype=np.float64)
                if arr is not None
                else np.zeros(0)
            )

    def series(self, name: str) -> FloatArray | None:
        """``series/<name>`` up to the current frame count, or None if absent."""
        with self._lock:
            arr = self._array(f"series/{name}")
            if arr is None or arr.ndim != 1:
                return None
            n = min(arr.shape[0], self.n_frames)
            return np.asarray(arr[:n], dtype=np.float64)

    def stats(self, name: str) -> FloatArray | None:
        """``stats/<name>`` (species, y, z) or a coordinate (1-D), or None if absent/empty."""
        with self._lock:
            arr = self._array(f"stats/{name}")
            if arr is None or 0 in arr.shape:
                return None
            return np.asarray(arr[...], dtype=np.float64)


@dataclass
class _SpeciesMeshes:
    """The batched meshes of one species: the frame itself and its periodic images."""

    members: npt.NDArray[np.int64]
    handles: dict[int, viser.BatchedMeshHandle] = field(default_factory=dict)


class StoreViewer:
    """A viser server showing one result store, on its own port.

    Args:
        store: a local store path or a store URL of the job server.
        host: interface to bind.
        port: port to bind; 0 picks a free one.
        token: bearer token for a store URL (sent as an ``Authorization`` header).
        poll_interval: seconds between re-reads of the store's shapes.
        verbose: let viser print its connection messages (its start-up banner always shows).
    """

    def __init__(
        self,
        store: str | Path,
        host: str = "127.0.0.1",
        port: int = 0,
        token: str | None = None,
        poll_interval: float = 0.5,
        verbose: bool = False,
    ) -> None:
        self.reader = StoreReader(store, token)
        self.poll_interval = poll_interval
        self._configure()
        self.current = -1
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._meshes: list[_SpeciesMeshes] = []
        self._surface_handles: list[viser.MeshHandle] = []
        self._wall_handles: list[Any] = []
        self._bed: npt.NDArray[np.bool_] | None = None
        self.surface: BedSurface | None = None
        self._series_key: tuple[int, int] = (-1, -1)
        self._stats_key: bytes = b""
        self._last_tick = time.monotonic()

        self.server = viser.ViserServer(host=host, port=port, verbose=verbose)
        self.server.scene.set_up_direction("+z")
        self.server.scene.world_axes.visible = False
        self.server.scene.configure_environment_map("studio", environment_intensity=0.25)
        self.server.scene.configure_default_lights(enabled=True, cast_shadow=False)
        self.server.gui.configure_theme(
            control_layout="floating",
            control_width="medium",
            show_share_button=False,
            titlebar_content=None,
        )
        self._sphere = _sphere_mesh(2)
        self._build_gui()
        self._draw_walls()
        self._set_initial_camera()
        self._update_panel_static()
        self._on_new_frames()
        self._thread = threading.Thread(target=self._loop, name="pipebed-viewer", daemon=True)
        self._thread.start()

    def _configure(self) -> None:
        """Geometry, species and scales from the root attributes (defaults while absent)."""
        attrs = self.reader.attrs
        self.configured = bool(attrs.get("scene") or attrs.get("domain"))
        self.domain = domain_from_attrs(attrs)
        self.species = species_from_attrs(attrs)
        self.length = reference_length(self.domain, self.species)
        self.u_bulk = bulk_velocity(attrs)
        self.u_ref = reference_velocity(attrs, self.species)

    def _late_configure(self) -> None:
        """The store's attributes appeared after the viewer opened: set the scene up again."""
        with self._lock:
            self._configure()
            self.title.content = self._title()
            self.show_images.disabled = not self.domain.periodic_x
            self.show_images.value = self.domain.periodic_x
            self.live.value = self.reader.status != "finished"
            self._draw_walls()
            self._set_initial_camera()
            self.set_camera("Oblique")
            self._update_panel_static()

    # ----------------------------------------------------------------------------- properties
    @property
    def url(self) -> str:
        """The viewer's address (http://host:port)."""
        return f"http://{self.server.get_host()}:{self.server.get_port()}"

    @property
    def port(self) -> int:
        """The port the viewer bound."""
        return self.server.get_port()

    @property
    def n_frames(self) -> int:
        """Number of frames readable now."""
        return self.reader.n_frames

    def _scaled(self, x: npt.ArrayLike) -> np.ndarray:
        return (np.asarray(x, dtype=np.float64) / self.length).astype(np.float32)

    def _images(self) -> tuple[int, ...]:
        return (-1, 0, 1) if self.domain.periodic_x else (0,)

    # ----------------------------------------------------------------------------- GUI
    def _build_gui(self) -> None:
        gui = self.server.gui
        self.title = gui.add_markdown(self._title())
        self.info = gui.add_html("")
        with gui.add_folder("Time"):
            self.frame_slider = gui.add_slider(
                "Frame", min=0, max=1, step=1, initial_value=0, disabled=True
            )
            self.play = gui.add_checkbox("Play", initial_value=False)
            self.speed = gui.add_slider("Frames / s", min=1, max=30, step=1, initial_value=5)
            self.live = gui.add_checkbox(
                "Live (follow the run)", initial_value=self.reader.status != "finished"
            )
        with gui.add_folder("Display"):
            self.colour_by = gui.add_dropdown(
                "Colour by", ("species", "streamwise speed"), initial_value="species"
            )
            self.mark_bed = gui.add_checkbox("Mark bed particles", initial_value=True)
            self.bed_fraction = gui.add_slider(
                "Bed: |u_x| / U_ref <",
                min=0.01,
                max=0.5,
                step=0.01,
                initial_value=BED_SPEED_FRACTION,
            )
            self.show_surface = gui.add_checkbox("Bed surface", initial_value=True)
            self.show_images = gui.add_checkbox(
                "Periodic images",
                initial_value=self.domain.periodic_x,
                disabled=not self.domain.periodic_x,
            )
            self.show_walls = gui.add_checkbox("Pipe / walls", initial_value=True)
            self.legend = gui.add_html("")
        with gui.add_folder("Camera"):
            self.camera_buttons = gui.add_button_group("View", ("Side", "End-on", "Oblique"))
        with gui.add_folder("Numbers"):
            self.shields = gui.add_html("")
            self.counts = gui.add_html("")
        self._series_folder = gui.add_folder("Mean streamwise velocity")
        with self._series_folder:
            self.series_note = gui.add_markdown("*no series yet*")
            self.series_plot: viser.GuiUplotHandle | None = None
        with gui.add_folder("Cross-section concentration"):
            self.stats_note = gui.add_markdown("*no statistics yet*")
            self._stats_folder = gui.add_folder("maps")
            self.stats_images: list[viser.GuiImageHandle] = []

        self.frame_slider.on_update(self._on_slider)
        for handle in (self.colour_by, self.mark_bed, self.bed_fraction, self.show_surface):
            handle.on_update(lambda _: self.redraw())
        self.colour_by.on_update(lambda _: self._update_legend())
        self.show_images.on_update(lambda _: self._on_images_toggle())
        self.show_walls.on_update(lambda _: self._on_walls_toggle())
        self.camera_buttons.on_click(self._on_camera)
        self.live.on_update(lambda _: self._follow())

    def _title(self) -> str:
        name = (self.reader.attrs.get("scene") or {}).get("name")
        name = name or Path(self.reader.location.rstrip("/")).name
        note = "" if self.configured else " (waiting for the store)"
        return f"**pipebed** · {html.escape(str(name))}{note}"

    def _on_slider(self, event: viser.GuiEvent) -> None:
        value = int(self.frame_slider.value)
        if event.client is not None and value < self.n_frames - 1:
            self.live.value = False
        self.show_frame(value)

    def _on_camera(self, event: viser.GuiEvent) -> None:
        if event.client is not None:
            self.set_camera(str(self.camera_buttons.value), event.client)

    def _on_images_toggle(self) -> None:
        self._draw_walls()
        self.redraw()

    def _on_walls_toggle(self) -> None:
        for handle in self._wall_handles:
            handle.visible = self.show_walls.value

    def _follow(self) -> None:
        if self.live.value and self.n_frames:
            self.frame_slider.value = self.n_frames - 1

    # ----------------------------------------------------------------------------- camera
    def drawn_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper corners of what is drawn (in D): the domain, with its periodic
        images along x when they are shown."""
        lengths = self.domain.lengths / self.length
        lo, hi = np.zeros(3), lengths.copy()
        if self.domain.periodic_x and self.show_images.value:
            lo[0], hi[0] = -lengths[0], 2.0 * lengths[0]
        return lo, hi

    def camera_pose(self, preset: str) -> tuple[np.ndarray, np.ndarray]:
        """(position, look_at) of a camera preset: ``Side``, ``End-on`` or ``Oblique``.

        The camera looks at the centre of what is drawn from the preset's direction, at the
        distance where all of it fits in the view (``fit_distance``): the whole pipe, periodic
        images included, on open.
        """
        lo, hi = self.drawn_bounds()
        centre = 0.5 * (lo + hi)
        centre[1:] = self.domain.axis / self.length
        direction = {
            "Side": np.array([0.0, -1.0, 0.0]),
            "End-on": np.array([-1.0, 0.0, 0.0]),
        }.get(preset, np.array([-0.35, -0.85, 0.45]))
        direction = direction / np.linalg.norm(direction)
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                            for z in (lo[2], hi[2])])
        dist = fit_distance(corners, centre, direction)
        return centre + dist * direction, centre

    def set_camera(self, preset: str, client: viser.ClientHandle | None = None) -> None:
        """Move one client's camera (or every client's) to a preset."""
        pos, look = self.camera_pose(preset)
        clients = [client] if client is not None else list(self.server.get_clients().values())
        for c in clients:
            with c.atomic():
                c.camera.up_direction = (0.0, 0.0, 1.0)
                c.camera.look_at = look
                c.camera.position = pos

    def _set_initial_camera(self) -> None:
        pos, look = self.camera_pose("Oblique")
        cam = self.server.initial_camera
        cam.up = (0.0, 0.0, 1.0)
        cam.look_at = tuple(look)
        cam.position = tuple(pos)
        cam.fov = CAMERA_FOV
        cam.near = 0.01
        cam.far = 100.0 * float(np.max(self.domain.lengths) / self.length)

    # ----------------------------------------------------------------------------- walls
    def _draw_walls(self) -> None:
        scene = self.server.scene
        for handle in self._wall_handles:
            handle.remove()
        self._wall_handles = []
        lx = float(self.domain.lengths[0]) / self.length
        shifts = self._images() if self.show_images.value else (0,)
        visible = self.show_walls.value
        if self.domain.kind == "pipe" and self.domain.pipe_diameter is not None:
            verts, faces = pipe_mesh(
                lx, 0.5 * self.domain.pipe_diameter / self.length, self.domain.axis / self.length
            )
            for k in shifts:
                self._wall_handles.append(
                    scene.add_mesh_simple(
                        f"/walls/pipe{k:+d}",
                        verts,
                        faces,
                        color=PIPE_COLOUR,
                        opacity=0.3,
                        side="back",
                        cast_shadow=False,
                        receive_shadow=False,
                        position=(k * lx, 0.0, 0.0),
                        visible=visible,
                    )
                )
            ring = verts[: len(verts) // 2]
            segs = np.stack([ring, np.roll(ring, -1, axis=0)], axis=1)
            # Rings at both ends of the period (x = 0 and x = L).
            ends = np.concatenate(
                [segs + np.array([x, 0.0, 0.0], dtype=np.float32) for x in (0.0, lx)]
            )
            self._wall_handles.append(
                scene.add_line_segments(
                    "/walls/ends",
                    ends,
                    colors=(90, 110, 140),
                    thickness=1.5,
                    thickness_units="screen",
                    visible=visible,
                )
            )
        else:
            lengths = self.domain.lengths / self.length
            for k in shifts:
                if self.domain.kind == "box":
                    for n, (verts, faces) in enumerate(box_wall_meshes(lengths, self.domain.walls)):
                        self._wall_handles.append(
                            scene.add_mesh_simple(
                                f"/walls/box{k:+d}/{n}",
                                verts,
                                faces,
                                color=PIPE_COLOUR,
                                opacity=0.18,
                                side="double",
                                cast_shadow=False,
                                receive_shadow=False,
                                position=(k * lx, 0.0, 0.0),
                                visible=visible,
                            )
                        )
                self._wall_handles.append(
                    scene.add_line_segments(
                        f"/walls/edges{k:+d}",
                        box_edges(lengths),
                        colors=(90, 110, 140),
                        thickness=1.0 if k else 1.5,
                        thickness_units="screen",
                        position=(k * lx, 0.0, 0.0),
                        visible=visible,
                    )
                )

    # ----------------------------------------------------------------------------- frames
    def _ensure_meshes(self) -> None:
        if self._meshes or self.reader.n_particles == 0:
            return
        ids = self.reader.species_id
        for s in range(max(len(self.species), int(ids.max()) + 1)):
            self._meshes.append(_SpeciesMeshes(members=np.flatnonzero(ids == s)))

    def _colours(self, s: int, vel: FloatArray, bed: np.ndarray) -> np.ndarray:
        n = len(vel)
        if self.colour_by.value == "streamwise speed":
            return colormap(vel[:, 0] / self.u_ref, 0.0, SPEED_RANGE)
        base = np.tile(np.asarray(species_colour(s), dtype=np.float64), (n, 1))
        if self.mark_bed.value:
            base[bed] = bed_colour(species_colour(s))
        return base.astype(np.uint8)

    def show_frame(self, frame: int) -> None:
        """Draw frame ``frame`` (clipped to the frames readable now)."""
        with self._lock:
            if self.n_frames == 0:
                return
            frame = int(min(max(frame, 0), self.n_frames - 1))
            pos, vel = self.reader.frame(frame)
            self.current = frame
            self.push_frame(pos, vel)
            self._update_info()

    def redraw(self) -> None:
        """Draw the current frame again (after a display setting changed)."""
        if self.current >= 0:
            self.show_frame(self.current)

    def push_frame(self, pos: FloatArray, vel: FloatArray) -> None:
        """Send a frame's particles (and bed surface) to the clients."""
        self._ensure_meshes()
        scene = self.server.scene
        lx = float(self.domain.lengths[0]) / self.length
        if all_at_rest(vel):
            bed = np.zeros(len(vel), dtype=bool)
            self._bed = None
        else:
            bed = bed_mask(vel[:, 0], self.u_ref, float(self.bed_fraction.value))
            self._bed = bed
        shifts = self._images() if self.show_images.value else (0,)
        radii = 0.5 * self.reader.diameter
        with self.server.atomic():
            for s, meshes in enumerate(self._meshes):
                m = meshes.members
                if len(m) == 0:
                    continue
                p = self._scaled(pos[m])
                colours = self._colours(s, vel[m], bed[m])
                for k in self._images():
                    handle = meshes.handles.get(k)
                    visible = k in shifts
                    if handle is None:
                        if not visible:
                            continue
                        meshes.handles[k] = scene.add_batched_meshes_simple(
                            f"/particles/{s}/image{k:+d}",
                            *self._sphere,
                            batched_wxyzs=np.tile(
                                np.array([1.0, 0.0, 0.0, 0.0], dtype=np.float32), (len(m), 1)
                            ),
                            batched_positions=p,
                            batched_scales=self._scaled(radii[m]),
                            batched_colors=colours,
                            position=(k * lx, 0.0, 0.0),
                            cast_shadow=False,
                            receive_shadow=False,
                        )
                        continue
                    handle.visible = visible
                    if visible:
                        handle.batched_positions = p
                        handle.batched_colors = colours
            self._push_surface(pos, radii, shifts)

    def _push_surface(self, pos: FloatArray, radii: FloatArray, shifts: tuple[int, ...]) -> None:
        scene = self.server.scene
        for handle in self._surface_handles:
            handle.remove()
        self._surface_handles = []
        if not self.show_surface.value or len(pos) == 0:
            return
        d_ref = 2.0 * float(np.max(radii))
        surface = bed_surface(pos, radii, self.domain, d_ref)
        self.surface = surface
        period = float(self.domain.lengths[0]) if self.domain.periodic_x else None
        verts, faces = surface_mesh(surface, period)
        lx = float(self.domain.lengths[0]) / self.length
        if len(faces) == 0:
            return
        for k in shifts:
            self._surface_handles.append(
                scene.add_mesh_simple(
                    f"/bed/surface{k:+d}",
                    self._scaled(verts),
                    faces,
                    color=BED_SURFACE_COLOUR,
                    opacity=0.4,
                    side="double",
                    cast_shadow=False,
                    receive_shadow=False,
                    position=(k * lx, 0.0, 0.0),
                )
            )

    # ----------------------------------------------------------------------------- panel
    def _update_panel_static(self) -> None:
        theta = shields_numbers(self.reader.attrs, self.species, self.length)
        rows = "".join(
            f"<tr><td>{_swatch(s.colour)} {html.escape(s.name)}</td>"
            f"<td>d = {s.diameter * 1e3:.3g} mm</td>"
            f"<td>θ = {theta[s.name]:.3g}</td></tr>"
            if s.name in theta
            else f"<tr><td>{_swatch(s.colour)} {html.escape(s.name)}</td>"
            f"<td>d = {s.diameter * 1e3:.3g} mm</td><td>θ: –</td></tr>"
            for s in self.species
        )
        ub = f"U_b = {self.u_bulk:.4g} m/s" if self.u_bulk > 0 else "no flow"
        self.shields.content = (
            f"<div style='font-size:0.85em'><b>Shields numbers</b> ({ub}, D = "
            f"{self.length * 1e3:.4g} mm)<table>{rows}</table></div>"
        )
        self._update_legend()

    def _update_legend(self) -> None:
        if self.colour_by.value == "streamwise speed":
            label = "u_x / U_b" if self.u_bulk > 0 else "u_x / U_ref"
            self.legend.content = _gradient_html(SPEED_RANGE, label)
            return
        items = "".join(
            f"<div>{_swatch(s.colour)} {html.escape(s.name)} &nbsp; "
            f"{_swatch(tuple(int(c) for c in bed_colour(s.colour)))} bed</div>"
            for s in self.species
        )
        self.legend.content = f"<div style='font-size:0.85em'>{items}</div>"

    def t_star(self, t: float) -> float:
        """t U_b / D (or t itself without a flow)."""
        return t * self.u_bulk / self.length if self.u_bulk > 0 else t

    def _update_info(self) -> None:
        n = self.n_frames
        status = self.reader.status or "unknown"
        if n == 0 or self.current < 0:
            self.info.content = (
                f"<div style='font-size:0.9em'>status: {status}<br>no frames yet</div>"
            )
            return
        t = self.reader.time(self.current)
        step = self.reader.step(self.current)
        tlabel = f"t* = {self.t_star(t):.2f}" if self.u_bulk > 0 else f"t = {t:.4g} s"
        steplabel = f" · step {step}" if step is not None else ""
        self.info.content = (
            f"<div style='font-size:0.9em'><b>{tlabel}</b>{steplabel}<br>"
            f"frame {self.current + 1} / {n} · t = {t:.4g} s · status: {status}</div>"
        )
        bed = self._bed
        ids = self.reader.species_id
        if bed is not None and len(ids) != len(bed):
            return
        rows = "".join(
            f"<tr><td>{_swatch(s.colour)} {html.escape(s.name)}</td>"
            f"<td>{int(np.sum(ids == s.index))} particles</td>"
            + (
                f"<td>{int(np.sum(bed[ids == s.index]))} in the bed</td></tr>"
                if bed is not None
                else "<td>all at rest: no bed marked</td></tr>"
            )
            for s in self.species
        )
        self.counts.content = f"<div style='font-size:0.85em'><table>{rows}</table></div>"

    def _update_series(self) -> None:
        times = self.reader.times()
        curves = []
        for s in self.species:
            u = self.reader.series(MEAN_VELOCITY.format(species=s.name))
            if u is not None:
                curves.append((s, u))
        n = min([len(times)] + [len(u) for _, u in curves]) if curves else 0
        key = (n, len(curves))
        if key == self._series_key:
            return
        self._series_key = key
        if n < 2:
            return
        scale = self.u_bulk if self.u_bulk > 0 else 1.0
        x = np.array([self.t_star(t) for t in times[:n]])
        data = (x, *[u[:n] / scale for _, u in curves])
        if self.series_plot is not None and len(self.series_plot.data) == len(data):
            self.series_plot.data = data
            return
        series = (
            viser.uplot.Series(label="t*" if self.u_bulk > 0 else "t (s)"),
            *[
                viser.uplot.Series(label=s.name, stroke=f"rgb{s.colour}", width=2)
                for s, _ in curves
            ],
        )
        self.series_note.content = "u_x / U_b per species" if self.u_bulk > 0 else "u_x (m/s)"
        if self.series_plot is not None:
            self.series_plot.remove()
        with self._series_folder:
            self.series_plot = self.server.gui.add_uplot(
                data,
                series,
                scales={"x": {"time": False}},
                axes=(
                    {"label": series[0]["label"]},
                    {"label": "u_x / U_b" if self.u_bulk > 0 else "u_x (m/s)"},
                ),
                aspect=1.6,
            )

    def _update_stats(self) -> None:
        conc = self.reader.stats("concentration")
        if conc is None or conc.ndim != 3:
            return
        key = conc.tobytes()
        if key == self._stats_key:
            return
        self._stats_key = key
        vmax = max(float(np.nanmax(conc)), 1e-6)
        mask = None
        if self.domain.kind == "pipe" and self.domain.pipe_diameter:
            # Cell-centre coordinates: stored, or those of a uniform grid over the box.
            coords = []
            for axis, name in ((1, "y"), (2, "z")):
                c = self.reader.stats(name)
                n = conc.shape[axis]
                if c is None or len(c) != n:
                    c = (np.arange(n) + 0.5) * self.domain.lengths[axis] / n
                coords.append(c)
            yc, zc = self.domain.axis
            r2 = (0.5 * self.domain.pipe_diameter) ** 2
            mask = (coords[0][:, None] - yc) ** 2 + (coords[1][None, :] - zc) ** 2 <= r2
        self.stats_note.content = (
            f"solid volume fraction, y →, z ↑ (0 … {vmax:.2f}){_gradient_html(vmax, '')}"
        )
        images = [
            concentration_image(np.nan_to_num(conc[s]), vmax, mask=mask)
            for s in range(conc.shape[0])
        ]
        if len(images) != len(self.stats_images):
            for handle in self.stats_images:
                handle.remove()
            names = [s.name for s in self.species]
            with self._stats_folder:
                self.stats_images = [
                    self.server.gui.add_image(
                        img, label=names[i] if i < len(names) else str(i), format="png"
                    )
                    for i, img in enumerate(images)
                ]
            return
        for handle, img in zip(self.stats_images, images, strict=True):
            handle.image = img

    # ----------------------------------------------------------------------------- polling
    def refresh(self) -> bool:
        """Re-read the store now; returns True if the frame count changed."""
        changed = self.reader.refresh()
        if not self.configured and self.reader.attrs:
            self._late_configure()
        if changed:
            self._on_new_frames()
        return changed

    def _on_new_frames(self) -> None:
        with self._lock:
            n = self.n_frames
            if n:
                self.frame_slider.max = max(n - 1, 1)
                self.frame_slider.disabled = n < 2
                if self.current < 0 or (self.live.value and self.current != n - 1):
                    self.frame_slider.value = n - 1 if self.live.value else 0
                    if self.current < 0:
                        self.show_frame(int(self.frame_slider.value))
            self._update_info()
            self._update_series()
            self._update_stats()

    def _loop(self) -> None:
        next_poll = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_poll:
                next_poll = now + self.poll_interval
                try:
                    if not self.refresh():
                        self._update_info()
                except Exception:  # a poller must outlive a failed read (network, half-written)
                    log.warning("reading %s failed", self.reader.location, exc_info=True)
            if (
                self.play.value
                and self.n_frames > 1
                and now - self._last_tick >= 1.0 / float(self.speed.value)
            ):
                self._last_tick = now
                nxt = (self.current + 1) % self.n_frames
                self.frame_slider.value = nxt
            self._stop.wait(0.02)

    def close(self) -> None:
        """Stop polling and the viser server."""
        self._stop.set()
        self._thread.join(timeout=5.0)
        self.server.stop()


def _swatch(colour: tuple[int, ...]) -> str:
    return (
        f"<span style='display:inline-block;width:0.9em;height:0.9em;"
        f"background:rgb{tuple(colour)};border-radius:2px'></span>"
    )


def start_viewer(
    store: str | Path, host: str = "127.0.0.1", port: int = 0, token: str | None = None
) -> tuple[StoreViewer, str]:
    """Open a viewer of ``store`` in the background; returns it and its URL.

    Each call starts its own viser server on its own port (0 picks a free port); there is no
    token on it, so bind it to 127.0.0.1 or put it behind the job server
    (``server.views.Viewers``). Call ``viewer.close()`` to stop it.
    """
    viewer = StoreViewer(store, host=host, port=port, token=token)
    return viewer, viewer.url


def serve_store(
    store: str | Path, host: str = "127.0.0.1", port: int = 8080, token: str | None = None
) -> None:
    """Serve a viewer of ``store`` until interrupted, printing its URL (``pipebed view``)."""
    viewer, url = start_viewer(store, host=host, port=port, token=token)
    print(f"pipebed viewer of {store}: {url}", flush=True)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        viewer.close()


__all__: list[str] = [
    "BedSurface",
    "Domain",
    "SpeciesInfo",
    "StoreReader",
    "StoreViewer",
    "bed_mask",
    "bed_surface",
    "colormap",
    "domain_from_attrs",
    "serve_store",
    "reference_length",
    "shields_numbers",
    "species_from_attrs",
    "start_viewer",
    "surface_mesh",
]
