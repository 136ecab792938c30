"""The cell-list neighbour search (linear time) shared by the contact solver and the random
placement of ``engine.placement``, and the Verlet lists of the contact solver.

Cells are at least as wide as the largest interaction distance, so the neighbours of a point lie
in the 27 cells around its own (``neighbour_cell``: fewer along a periodic axis of one or two
cells, where the same cell would come up twice, and none beyond a wall). Distances use the
minimum image along periodic axes (``min_image``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

SERIAL_KERNEL = {"cache": True, "_nrt": False, "nogil": True}
"""Options of the serial twins of the parallel kernels (``*_serial``, for small systems) and of
the sub-step loop that calls them: no reference counting (Numba's ``_nrt`` option; the helpers
they call inherit it). They allocate nothing, and the reference counting of the arrays handed to
a helper once per particle made a serial loop 1.5-2x slower than the same loop under ``prange``
(measured with benchmarks/bench_contacts.py, docs/performance_contacts.md). They release the GIL
(``nogil``): the sub-step loop runs all of a stage's sub-steps in one call, and the job worker's
heartbeat thread must run meanwhile, or a cancelled job would not stop until the stage ends (a
parallel region releases the GIL by itself; the serial loop held it, and
``tests/test_server_faults.py::test_cancel_within_a_second_during_a_long_step`` failed)."""



@njit(cache=True)
def min_image(d: float, length: float, periodic: bool) -> float:
    """d - L round(d / L) along a periodic axis of length L, d otherwise."""
    if periodic:
        return d - length * math.floor(d / length + 0.5)
    return d


@njit(cache=True)
def cell_coord(xa: float, length: float, nc: int) -> int:
    """Index of the cell (of nc along an axis of ``length``) that holds coordinate ``xa``,
    clipped into 0..nc-1."""
    c = int(math.floor(xa / length * nc))
    return min(max(c, 0), nc - 1)


@njit(cache=True)
def neighbour_cell(c: int, o: int, nc: int, periodic: bool) -> int:
    """Cell c + o (o = -1, 0, 1) along an axis of nc cells, wrapped along a periodic axis;
    -1 when it lies beyond a wall or repeats a cell already visited (nc < 3, periodic)."""
    cc = c + o
    if periodic:
        if nc < 3 and (o == 1 or (nc == 1 and o == -1)):
            return -1
        return cc % nc
    if cc < 0 or cc >= nc:
        return -1
    return cc


@njit(cache=True)
def sort_into_cells(x: np.ndarray, lengths: np.ndarray, ncell: np.ndarray, cell_of: np.ndarray,
                    cell_start: np.ndarray, cell_order: np.ndarray) -> None:  # fmt: skip
    """Counting sort of the points into cells: cell_of[i] = (ci ny + cj) nz + ck, and the points
    of cell c are cell_order[cell_start[c]:cell_start[c + 1]] (serial, O(n + cells))."""
    n = x.shape[0]
    nx, ny, nz = ncell[0], ncell[1], ncell[2]
    cell_start[:] = 0
    for i in range(n):
        c = (cell_coord(x[i, 0], lengths[0], nx) * ny + cell_coord(x[i, 1], lengths[1], ny)) * nz
        c += cell_coord(x[i, 2], lengths[2], nz)
        cell_of[i] = c
        cell_start[c + 1] += 1
    for c in range(nx * ny * nz):
        cell_start[c + 1] += cell_start[c]
    for i in range(n):
        c = cell_of[i]
        cell_order[cell_start[c]] = i
        cell_start[c] += 1
    for c in range(nx * ny * nz, 0, -1):
        cell_start[c] = cell_start[c - 1]
    cell_start[0] = 0


@njit(cache=True)
def _scan(i: int, x: np.ndarray, radius: np.ndarray, lengths: np.ndarray, periodic: np.ndarray,
          ncell: np.ndarray, reach_pp: float, skin: float, cell_of: np.ndarray,
          cell_start: np.ndarray, cell_order: np.ndarray, nb_index: np.ndarray) -> int:  # fmt: skip
    """Verlet list of particle i: every j != i of the 27 cells around its own with
    |x_j - x_i| < R_i + R_j + reach_pp + skin, in cell order, written into nb_index[i] as far as
    it fits. Returns the list's full length."""
    nx, ny, nz = ncell[0], ncell[1], ncell[2]
    c = cell_of[i]
    ci, cj, ck = c // (ny * nz), (c // nz) % ny, c % nz
    cap = nb_index.shape[1]
    cnt = 0
    ri = radius[i]
    for oi in range(-1, 2):
        ii = neighbour_cell(ci, oi, nx, periodic[0])
        if ii < 0:
            continue
        for oj in range(-1, 2):
            jj = neighbour_cell(cj, oj, ny, periodic[1])
            if jj < 0:
                continue
            for ok in range(-1, 2):
                kk = neighbour_cell(ck, ok, nz, periodic[2])
                if kk < 0:
                    continue
                cc = (ii * ny + jj) * nz + kk
                for p in range(cell_start[cc], cell_start[cc + 1]):
                    j = cell_order[p]
                    if j == i:
                        continue
                    cut = ri + radius[j] + reach_pp + skin
                    dx = min_image(x[j, 0] - x[i, 0], lengths[0], periodic[0])
                    dy = min_image(x[j, 1] - x[i, 1], lengths[1], periodic[1])
                    dz = min_image(x[j, 2] - x[i, 2], lengths[2], periodic[2])
                    if dx * dx + dy * dy + dz * dz < cut * cut:
                        if cnt < cap:
                            nb_index[i, cnt] = j
                        cnt += 1
    return cnt


@njit(cache=True)
def _list_of(i: int, x: np.ndarray, radius: np.ndarray, lengths: np.ndarray,
             periodic: np.ndarray, ncell: np.ndarray, reach_pp: float, skin: float,
             cell_of: np.ndarray, cell_start: np.ndarray, cell_order: np.ndarray,
             nb_index: np.ndarray, nb_count: np.ndarray, nb_need: np.ndarray) -> None:  # fmt: skip
    cnt = _scan(i, x, radius, lengths, periodic, ncell, reach_pp, skin, cell_of, cell_start,
                cell_order, nb_index)  # fmt: skip
    nb_need[i] = cnt
    nb_count[i] = min(cnt, nb_index.shape[1])


@njit(cache=True)
def _fits(nb_need: np.ndarray, cap: int) -> bool:
    for i in range(nb_need.shape[0]):
        if nb_need[i] > cap:
            return False
    return True


@njit(parallel=True, cache=True)
def build_neighbours(
    x: np.ndarray,
    radius: np.ndarray,
    lengths: np.ndarray,
    periodic: np.ndarray,
    ncell: np.ndarray,
    reach_pp: float,
    skin: float,
    cell_of: np.ndarray,
    cell_start: np.ndarray,
    cell_order: np.ndarray,
    nb_index: np.ndarray,
    nb_count: np.ndarray,
    nb_need: np.ndarray,
) -> bool:
    """Verlet lists from a cell list (linear time): j is a neighbour of i when
    |x_j - x_i| < R_i + R_j + reach_pp + skin (minimum image along periodic axes; reach_pp of
    ``laws.lubrication_reach``); cells are at least the largest such distance wide. Counting
    sort of the particles into cells (``sort_into_cells``), then each particle scans the 27
    (fewer for small periodic axes) cells around its own (``_scan``), in parallel.
    Returns False (and the needed lengths in nb_need) when a list does not fit nb_index."""
    sort_into_cells(x, lengths, ncell, cell_of, cell_start, cell_order)
    for i in prange(x.shape[0]):
        _list_of(i, x, radius, lengths, periodic, ncell, reach_pp, skin, cell_of, cell_start,
                 cell_order, nb_index, nb_count, nb_need)  # fmt: skip
    return _fits(nb_need, nb_index.shape[1])


@njit(**SERIAL_KERNEL)
def build_neighbours_serial(
    x: np.ndarray,
    radius: np.ndarray,
    lengths: np.ndarray,
    periodic: np.ndarray,
    ncell: np.ndarray,
    reach_pp: float,
    skin: float,
    cell_of: np.ndarray,
    cell_start: np.ndarray,
    cell_order: np.ndarray,
    nb_index: np.ndarray,
    nb_count: np.ndarray,
    nb_need: np.ndarray,
) -> bool:
    """``build_neighbours`` on one thread, for small systems (``integration.SERIAL_BELOW``)."""
    sort_into_cells(x, lengths, ncell, cell_of, cell_start, cell_order)
    for i in range(x.shape[0]):
        _list_of(i, x, radius, lengths, periodic, ncell, reach_pp, skin, cell_of, cell_start,
                 cell_order, nb_index, nb_count, nb_need)  # fmt: skip
    return _fits(nb_need, nb_index.shape[1])


@njit(parallel=True, cache=True)
def carry_history(
    old_index: np.ndarray,
    old_count: np.ndarray,
    old_disp: np.ndarray,
    nb_index: np.ndarray,
    nb_count: np.ndarray,
    nb_disp: np.ndarray,
) -> None:
    """Moves each contact's delta_t from its slot in the old list to the new list."""
    for i in prange(nb_index.shape[0]):
        _carry_one(i, old_index, old_count, old_disp, nb_index, nb_count, nb_disp)


@njit(**SERIAL_KERNEL)
def carry_history_serial(
    old_index: np.ndarray,
    old_count: np.ndarray,
    old_disp: np.ndarray,
    nb_index: np.ndarray,
    nb_count: np.ndarray,
    nb_disp: np.ndarray,
) -> None:
    """``carry_history`` on one thread."""
    for i in range(nb_index.shape[0]):
        _carry_one(i, old_index, old_count, old_disp, nb_index, nb_count, nb_disp)


@njit(cache=True)
def _carry_one(i: int, old_index: np.ndarray, old_count: np.ndarray, old_disp: np.ndarray,
               nb_index: np.ndarray, nb_count: np.ndarray, nb_disp: np.ndarray
               ) -> None:  # fmt: skip
    for s in range(nb_count[i]):
        nb_disp[i, s, 0] = nb_disp[i, s, 1] = nb_disp[i, s, 2] = 0.0
    for s in range(old_count[i]):
        d = old_disp[i, s]
        if d[0] == 0.0 and d[1] == 0.0 and d[2] == 0.0:
            continue
        j = old_index[i, s]
        for t in range(nb_count[i]):
            if nb_index[i, t] == j:
                nb_disp[i, t, 0], nb_disp[i, t, 1], nb_disp[i, t, 2] = d[0], d[1], d[2]
                break
