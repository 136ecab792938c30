"""Ghost layers on the device: engine/boundary.py's rules, one kernel per axis.

Along a periodic axis a[0] = a[n], a[n+1] = a[1]; along a walled one the normal velocity is zero
on the wall faces (a[0] = a[n] = a[n+1] = 0), a tangential component is mirrored oddly
(a[0] = -a[1], a[n+1] = -a[n]) and the pressure evenly (a[0] = a[1], a[n+1] = a[n]). Each kernel
fills the ghosts of up to four fields along its axis over every padded line (so, run x, y, z in
turn, edges and corners take engine/boundary.fill_ghosts's values exactly).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numba import cuda

from ..boundary import PRESSURE
from .device import launch, zeros


@cuda.jit(device=True)
def _ghost(f: Any, a0: int, a1: int, axis: int, component: int, walled: int) -> None:
    """The ghosts of the line along ``axis`` through (a0, a1), the other two indices in order."""
    n = f.shape[axis] - 2
    if axis == 0:
        lo, lo1, hi, hi1, wall = (0, a0, a1), (1, a0, a1), (n + 1, a0, a1), (n, a0, a1), (n, a0, a1)
    elif axis == 1:
        lo, lo1, hi, hi1, wall = (a0, 0, a1), (a0, 1, a1), (a0, n + 1, a1), (a0, n, a1), (a0, n, a1)
    else:
        lo, lo1, hi, hi1, wall = (a0, a1, 0), (a0, a1, 1), (a0, a1, n + 1), (a0, a1, n), (a0, a1, n)
    if walled == 0:
        f[lo] = f[hi1]
        f[hi] = f[lo1]
    elif component == axis:
        f[lo] = 0.0
        f[wall] = 0.0
        f[hi] = 0.0
    elif component == PRESSURE:
        f[lo] = f[lo1]
        f[hi] = f[hi1]
    else:
        f[lo] = -f[lo1]
        f[hi] = -f[hi1]


@cuda.jit(cache=True)
def ghosts_along(f0: Any, f1: Any, f2: Any, f3: Any, c0: int, c1: int, c2: int, c3: int,
                 count: int, axis: int, walled: int) -> None:
    """The ghosts along ``axis`` of the first ``count`` fields (components c0..c3, -1: p) on
    every padded line of that axis."""
    n0 = f0.shape[1] if axis == 0 else f0.shape[0]
    n1 = f0.shape[1] if axis == 2 else f0.shape[2]
    for idx in range(cuda.grid(1), n0 * n1, cuda.gridsize(1)):
        a0 = idx // n1
        a1 = idx - a0 * n1
        _ghost(f0, a0, a1, axis, c0, walled)
        if count > 1:
            _ghost(f1, a0, a1, axis, c1, walled)
        if count > 2:
            _ghost(f2, a0, a1, axis, c2, walled)
        if count > 3:
            _ghost(f3, a0, a1, axis, c3, walled)


_SPARE: list[Any] = []


def _spare() -> Any:
    """A one-cell array for the unused field arguments (an array passed twice would be copied
    back twice under the simulator, the stale copy last)."""
    if not _SPARE:
        _SPARE.append(zeros((1, 1, 1)))
    return _SPARE[0]


def fill_along(fields: Sequence[Any], components: Sequence[int], axis: int,
               walled: np.ndarray) -> None:
    """The ghosts along one axis of up to four fields."""
    f = list(fields) + [_spare()] * (4 - len(fields))
    c = list(components) + [components[0]] * (4 - len(components))
    shape = fields[0].shape
    lines = int(np.prod(shape)) // shape[axis]
    ghosts_along[launch(lines)](*f, *c, len(fields), axis, int(walled[axis]))


def fill_ghosts(fields: Sequence[Any], components: Sequence[int], walled: np.ndarray) -> None:
    """engine/boundary.fill_ghosts of each field, x, y, z in turn."""
    for axis in range(3):
        fill_along(fields, components, axis, walled)


def fill_velocity_ghosts(u: Any, v: Any, w: Any, walled: np.ndarray) -> None:
    fill_ghosts((u, v, w), (0, 1, 2), walled)
