"""The pipe wall by the seamless virtual boundary method (Nishida & Sasao 2006), eqs (7), (12).

For each velocity component, on its own staggered points of the cross-section:
- every point inside the wall (r >= R) is forced to the wall velocity, U = 0;
- every fluid point with a solid neighbour (+-y, +-z) is forced to the linear interpolation
  between the wall (u = 0) and its neighbour one cell further into the fluid, along the grid line
  most aligned with the wall normal:  U = u_nb t / (t + dx),  t the distance to the wall along
  that line;
- G = (U - u*) / (zeta_k dt)  (12),  so u** = u* + zeta_k dt G = U  (7).
Targets are computed from u* first and then written, so the result does not depend on the order.
The ghost layers are refilled after the forcing (it writes the planes next to the periodic seams),
so the divergence of (9) sees the field it corrects. The masks and weights are built once; the
pipe is invariant along x.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from .boundary import fill_velocity_ghosts
from .domain import Domain
from .fluid import RowExtent
from .grid import Grid
from .model import StageModel


@dataclass(frozen=True)
class ForcingPoints:
    """Cross-section points of one component: interpolated (j, k, j_nb, k_nb, weight), solid."""

    j: np.ndarray
    k: np.ndarray
    j_nb: np.ndarray
    k_nb: np.ndarray
    weight: np.ndarray
    solid_j: np.ndarray
    solid_k: np.ndarray
    fluid_j: np.ndarray
    fluid_k: np.ndarray
    fluid_rows: RowExtent


def forcing_points(grid: Grid, component: int, radius: float, centre: tuple[float, float]
                   ) -> ForcingPoints:
    """Classify the cross-section points of ``component`` and build the interpolation stencil."""
    ny, nz = grid.shape[1], grid.shape[2]
    y = grid.coordinates(component, 1)[1:ny + 1] - centre[0]
    z = grid.coordinates(component, 2)[1:nz + 1] - centre[1]
    yy, zz = np.meshgrid(y, z, indexing="ij")
    r = np.hypot(yy, zz)
    solid = r >= radius
    padded = np.pad(solid, 1, mode="wrap")
    near = ~solid & (padded[2:, 1:-1] | padded[:-2, 1:-1] | padded[1:-1, 2:] | padded[1:-1, :-2])
    jj, kk = np.nonzero(near)
    dy, dz = yy[jj, kk], zz[jj, kk]
    along_y = np.abs(dy) >= np.abs(dz)
    t = np.where(along_y,
                 np.sqrt(np.maximum(radius**2 - dz**2, 0.0)) - np.abs(dy),
                 np.sqrt(np.maximum(radius**2 - dy**2, 0.0)) - np.abs(dz))
    j_nb = jj - np.where(along_y, np.sign(dy), 0).astype(np.int64)
    k_nb = kk - np.where(along_y, 0, np.sign(dz)).astype(np.int64)
    if solid[j_nb, k_nb].any():
        raise ValueError("pipe wall: the grid is too coarse to resolve the wall "
                         "(an interpolation neighbour lies in the wall)")
    sj, sk = np.nonzero(solid)
    fj, fk = np.nonzero(~solid)
    one = np.int64(1)
    return ForcingPoints(jj + one, kk + one, j_nb + one, k_nb + one, t / (t + grid.dx),
                         sj + one, sk + one, fj + one, fk + one,
                         RowExtent.of_points(fj + one, fk + one, ny + 2))


def fluid_rows(grid: Grid, points: list[ForcingPoints]) -> RowExtent:
    """The cells of each row (i, j) between the first and the last where any of the three
    components is not inside the wall: the predictor steps those; outside them every
    component is solid and (7) sets it to U = 0 whatever the predictor wrote."""
    ny, nz = grid.shape[1], grid.shape[2]
    solid = np.ones((ny + 2, nz + 2), dtype=bool)
    for pts in points:
        one = np.zeros((ny + 2, nz + 2), dtype=bool)
        one[pts.solid_j, pts.solid_k] = True
        solid &= one
    solid[:, 0] = solid[:, -1] = True
    fluid = ~solid
    fluid[0] = fluid[-1] = False
    any_fluid = fluid.any(axis=1)
    k_first = np.where(any_fluid, fluid.argmax(axis=1), 1)
    k_last = np.where(any_fluid, nz + 1 - fluid[:, ::-1].argmax(axis=1), 0)
    return RowExtent(k_first.astype(np.int64), k_last.astype(np.int64))


@njit(parallel=True, cache=True)
def force_wall(f: np.ndarray, j: np.ndarray, k: np.ndarray, j_nb: np.ndarray, k_nb: np.ndarray,
               weight: np.ndarray, fluid_first: np.ndarray, fluid_last: np.ndarray,
               buffer: np.ndarray) -> None:
    """u** = U at the forcing points of every cross-section i, eqs (7), (12): the interpolated
    points, then U = 0 at every point of row (i, j) outside its fluid run
    fluid_first[j]..fluid_last[j] (inside the wall)."""
    nx, ny, nz = f.shape[0] - 2, f.shape[1] - 2, f.shape[2] - 2
    for i in prange(1, nx + 1):
        for m in range(j.size):
            buffer[i - 1, m] = weight[m] * f[i, j_nb[m], k_nb[m]]
        for m in range(j.size):
            f[i, j[m], k[m]] = buffer[i - 1, m]
        for jj in range(1, ny + 1):
            for kk in range(1, min(fluid_first[jj], nz + 1)):
                f[i, jj, kk] = 0.0
            for kk in range(max(fluid_last[jj] + 1, 1), nz + 1):
                f[i, jj, kk] = 0.0


class PipeWall(StageModel):
    """The seamless virtual boundary of the domain's pipe (along x, radius R, axis ``centre``)."""

    name = "wall_forcing"

    def __init__(self, grid: Grid, domain: Domain) -> None:
        self.grid = grid
        self.radius = domain.radius
        self.centre = domain.centre
        self.points = [forcing_points(grid, c, self.radius, self.centre) for c in range(3)]
        self.rows = fluid_rows(grid, self.points)
        self.buffers = [np.zeros((grid.shape[0], p.j.size), dtype=grid.dtype)
                        for p in self.points]
        self.walled = np.array([not p for p in grid.periodic], dtype=np.int64)

    def force(self, u: np.ndarray, v: np.ndarray, w: np.ndarray) -> None:
        """u** = U in place, (7) and (12); the ghost layers of u, v, w refilled."""
        for f, pts, buf in zip((u, v, w), self.points, self.buffers, strict=True):
            force_wall(f, pts.j, pts.k, pts.j_nb, pts.k_nb, pts.weight, *pts.fluid_rows.bounds,
                       buf)
        fill_velocity_ghosts(u, v, w, self.walled)

    def stage(self, u: np.ndarray, v: np.ndarray, w: np.ndarray, k: int, zeta_dt: float) -> None:
        """u* -> u**: the same forcing in every stage."""
        self.force(u, v, w)
