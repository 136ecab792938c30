"""What the viewer draws, as arrays: the colours and the meshes of pipe, walls and spheres."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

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
VIRIDIS = np.array(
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
#: Vertical field of view of the camera (radians).
CAMERA_FOV = math.radians(50.0)


#: Width over height of the part of the page the scene is framed in: a wide browser window
#: less the floating control panel on the right.
VIEW_ASPECT = 1.2
PIPE_COLOUR = (150, 175, 200)


BED_SURFACE_COLOUR = (200, 165, 95)
_BED_GREY = np.array([55.0, 55.0, 55.0])


def colormap(values: npt.ArrayLike, vmin: float = 0.0, vmax: float = 1.0) -> np.ndarray:
    """Map values to viridis colours (uint8 RGB), clipping to [vmin, vmax]."""
    v = np.asarray(values, dtype=np.float64)
    span = vmax - vmin if vmax > vmin else 1.0
    s = np.clip((v - vmin) / span, 0.0, 1.0) * (len(VIRIDIS) - 1)
    s = np.nan_to_num(s)
    i = np.minimum(s.astype(np.int64), len(VIRIDIS) - 2)
    f = (s - i)[..., None]
    rgb = VIRIDIS[i] * (1.0 - f) + VIRIDIS[i + 1] * f
    return np.round(rgb).astype(np.uint8)


def species_colour(index: int) -> tuple[int, int, int]:
    """The palette colour of species ``index``."""
    return PALETTE[index % len(PALETTE)]


def bed_colour(colour: npt.ArrayLike) -> np.ndarray:
    """Darker, desaturated version of a colour, for bed particles."""
    return np.round(0.45 * np.asarray(colour, dtype=np.float64) + 0.55 * _BED_GREY)


def sphere_mesh(subdivisions: int = 2) -> tuple[np.ndarray, np.ndarray]:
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
