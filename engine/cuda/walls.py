"""The pipe wall on the device: the seamless virtual boundary of engine/walls.py, eqs (7), (12).

At every cross-section i, each interpolated point of a component is forced to
U = weight * u_nb (weight = t / (t + dx), the linear interpolation between the wall and the
neighbour one cell further into the fluid), each point inside the wall to U = 0, so that
u** = u* + zeta_k dt G = U with G = (U - u*) / (zeta_k dt) (12), (7). As on the host the targets
are computed from u* first (``wall_targets``) and written after (``wall_write``): a
neighbour may itself be a forcing point. The forcing lists of the three components are those of
``engine.walls.PipeWall``, concatenated with the component of each point and copied to the
device once.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numba import cuda

from ..model import StageModel
from ..walls import PipeWall
from .boundary import fill_velocity_ghosts
from .device import launch, to_device, zeros


@cuda.jit(cache=True)
def wall_targets(u: Any, v: Any, w: Any, comp: Any, j_nb: Any, k_nb: Any, weight: Any,
                 buffer: Any) -> None:
    """buffer[i - 1, m] = U = weight_m u*[i, j_nb_m, k_nb_m] of component comp_m, (7)."""
    nx = u.shape[0] - 2
    n = comp.size
    for idx in range(cuda.grid(1), nx * n, cuda.gridsize(1)):
        i = idx // n
        m = idx - i * n
        c = comp[m]
        if c == 0:
            value = u[i + 1, j_nb[m], k_nb[m]]
        elif c == 1:
            value = v[i + 1, j_nb[m], k_nb[m]]
        else:
            value = w[i + 1, j_nb[m], k_nb[m]]
        buffer[i, m] = weight[m] * value


@cuda.jit(cache=True)
def wall_write(u: Any, v: Any, w: Any, comp: Any, j: Any, k: Any, buffer: Any, solid_comp: Any,
               solid_j: Any, solid_k: Any) -> None:
    """u** = u* + zeta_k dt G = U, (7) with (12): the interpolated points from ``buffer``, the
    points inside the wall to U = 0."""
    nx = u.shape[0] - 2
    n = comp.size
    total = n + solid_comp.size
    for idx in range(cuda.grid(1), nx * total, cuda.gridsize(1)):
        i = idx // total
        m = idx - i * total
        if m < n:
            c, jj, kk, value = comp[m], j[m], k[m], buffer[i, m]
        else:
            s = m - n
            c, jj, kk, value = solid_comp[s], solid_j[s], solid_k[s], 0.0
        if c == 0:
            u[i + 1, jj, kk] = value
        elif c == 1:
            v[i + 1, jj, kk] = value
        else:
            w[i + 1, jj, kk] = value


class DevicePipeWall(StageModel):
    """``engine.walls.PipeWall`` on device arrays: its forcing lists copied once."""

    name = "wall_forcing"

    def __init__(self, wall: PipeWall) -> None:
        self.host = wall
        self.grid, self.radius, self.centre = wall.grid, wall.radius, wall.centre
        self.walled = wall.walled
        pts = wall.points

        def joined(attr: str) -> Any:
            return to_device(np.concatenate([getattr(p, attr) for p in pts]).astype(np.int64))

        self.comp = to_device(np.concatenate([np.full(p.j.size, c, dtype=np.int64)
                                              for c, p in enumerate(pts)]))
        self.j, self.k, self.j_nb, self.k_nb = (joined(a) for a in ("j", "k", "j_nb", "k_nb"))
        self.weight = to_device(np.concatenate([p.weight for p in pts]))
        self.solid_comp = to_device(np.concatenate([np.full(p.solid_j.size, c, dtype=np.int64)
                                                    for c, p in enumerate(pts)]))
        self.solid_j, self.solid_k = joined("solid_j"), joined("solid_k")
        self.buffer = zeros((wall.grid.shape[0], int(self.comp.size)))

    def force(self, u: Any, v: Any, w: Any) -> None:
        """u** = U in place, (7) and (12); the ghost layers of u, v, w refilled."""
        nx = self.grid.shape[0]
        wall_targets[launch(nx * self.comp.size)](u, v, w, self.comp, self.j_nb, self.k_nb,
                                                  self.weight, self.buffer)
        wall_write[launch(nx * (self.comp.size + self.solid_comp.size))](
            u, v, w, self.comp, self.j, self.k, self.buffer, self.solid_comp, self.solid_j,
            self.solid_k)
        fill_velocity_ghosts(u, v, w, self.walled)

    def stage(self, u: Any, v: Any, w: Any, k: int, zeta_dt: float) -> None:
        """u* -> u**: the same forcing in every stage."""
        self.force(u, v, w)
