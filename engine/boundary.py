"""Ghost layers: periodic images and no-slip box walls (docs/conventions.md).

Along an axis with walls, the normal velocity is zero on the wall faces (padded indices 0 and n)
and a tangential component is mirrored, a[0] = -a[1], a[n+1] = -a[n], so that its average on the
wall is zero; the pressure (and the pressure correction) is mirrored evenly, a[0] = a[1], which is
the homogeneous Neumann condition of the projection. Along a periodic axis a[0] = a[n],
a[n+1] = a[1].
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

PRESSURE = -1


@njit(cache=True)
def ghost_x(f: np.ndarray, j: int, k: int, component: int, walled: int) -> None:
    """The x ghosts (and the wall face of u) of line (j, k)."""
    nx = f.shape[0] - 2
    if walled == 0:
        f[0, j, k] = f[nx, j, k]
        f[nx + 1, j, k] = f[1, j, k]
    elif component == 0:
        f[0, j, k] = 0.0
        f[nx, j, k] = 0.0
        f[nx + 1, j, k] = 0.0
    elif component == PRESSURE:
        f[0, j, k] = f[1, j, k]
        f[nx + 1, j, k] = f[nx, j, k]
    else:
        f[0, j, k] = -f[1, j, k]
        f[nx + 1, j, k] = -f[nx, j, k]


@njit(cache=True)
def ghost_y(f: np.ndarray, i: int, k: int, component: int, walled: int) -> None:
    """The y ghosts (and the wall face of v) of line (i, k)."""
    ny = f.shape[1] - 2
    if walled == 0:
        f[i, 0, k] = f[i, ny, k]
        f[i, ny + 1, k] = f[i, 1, k]
    elif component == 1:
        f[i, 0, k] = 0.0
        f[i, ny, k] = 0.0
        f[i, ny + 1, k] = 0.0
    elif component == PRESSURE:
        f[i, 0, k] = f[i, 1, k]
        f[i, ny + 1, k] = f[i, ny, k]
    else:
        f[i, 0, k] = -f[i, 1, k]
        f[i, ny + 1, k] = -f[i, ny, k]


@njit(cache=True)
def ghost_z(f: np.ndarray, i: int, j: int, component: int, walled: int) -> None:
    """The z ghosts (and the wall face of w) of line (i, j)."""
    nz = f.shape[2] - 2
    if walled == 0:
        f[i, j, 0] = f[i, j, nz]
        f[i, j, nz + 1] = f[i, j, 1]
    elif component == 2:
        f[i, j, 0] = 0.0
        f[i, j, nz] = 0.0
        f[i, j, nz + 1] = 0.0
    elif component == PRESSURE:
        f[i, j, 0] = f[i, j, 1]
        f[i, j, nz + 1] = f[i, j, nz]
    else:
        f[i, j, 0] = -f[i, j, 1]
        f[i, j, nz + 1] = -f[i, j, nz]


@njit(parallel=True, cache=True)
def fill_ghosts(f: np.ndarray, component: int, walled: np.ndarray) -> None:
    """Fill the ghost layers of a padded field in place; ``walled[a]`` is 1 for a walled axis.

    Axes are filled in the order x, y, z so that edges and corners take consistent values
    (each rule copies, negates or zeroes along its own axis, so any order that fills an axis
    over the other axes' ghosts too gives the same values).
    """
    for j in prange(f.shape[1]):
        for k in range(f.shape[2]):
            ghost_x(f, j, k, component, walled[0])
    for i in prange(f.shape[0]):
        for k in range(f.shape[2]):
            ghost_y(f, i, k, component, walled[1])
    for i in prange(f.shape[0]):
        for j in range(f.shape[1]):
            ghost_z(f, i, j, component, walled[2])


def fill_velocity_ghosts(u: np.ndarray, v: np.ndarray, w: np.ndarray, walled: np.ndarray) -> None:
    fill_ghosts(u, 0, walled)
    fill_ghosts(v, 1, walled)
    fill_ghosts(w, 2, walled)
