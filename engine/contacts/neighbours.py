"""The cell-list neighbour search (linear time) shared by the contact solver and the random
placement of ``engine.placement``, and the Verlet lists of the contact solver.

Cells are at least as wide as the largest interaction distance, so the neighbours of a point lie
in the 27 cells around its own (``around``: fewer along a periodic axis of one or two cells,
where the same cell would come up twice, and none beyond a wall). Distances use the minimum image
along periodic axes (``min_image``, ``distance2``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from pipebed.engine.contacts.jit import parallel_and_serial


@njit(cache=True)
def min_image(d: float, length: float, periodic: bool) -> float:
    """d - L round(d / L) along a periodic axis of length L, d otherwise."""
    if periodic:
        return d - length * math.floor(d / length + 0.5)
    return d


@njit(cache=True, inline="always")
def separation(x: np.ndarray, a: int, y: np.ndarray, b: int, lengths: np.ndarray,
               periodic: np.ndarray) -> tuple[float, float, float]:  # fmt: skip
    """y[b] - x[a] (rows of two (n, 3) arrays), minimum image along periodic axes."""
    return (min_image(y[b, 0] - x[a, 0], lengths[0], periodic[0]),
            min_image(y[b, 1] - x[a, 1], lengths[1], periodic[1]),
            min_image(y[b, 2] - x[a, 2], lengths[2], periodic[2]))  # fmt: skip


@njit(cache=True, inline="always")
def distance2(x: np.ndarray, a: int, y: np.ndarray, b: int, lengths: np.ndarray,
              periodic: np.ndarray) -> float:  # fmt: skip
    """|y[b] - x[a]|^2, minimum image (``separation``)."""
    dx, dy, dz = separation(x, a, y, b, lengths, periodic)
    return dx * dx + dy * dy + dz * dz


@njit(cache=True)
def cell_coord(xa: float, length: float, nc: int) -> int:
    """Index of the cell (of nc along an axis of ``length``) that holds coordinate ``xa``,
    clipped into 0..nc-1."""
    c = int(math.floor(xa / length * nc))
    return min(max(c, 0), nc - 1)


@njit(cache=True)
def cell_index(x: np.ndarray, i: int, lengths: np.ndarray, ncell: np.ndarray) -> int:
    """Flat index (ci ny + cj) nz + ck of the cell that holds point x[i]."""
    c = cell_coord(x[i, 0], lengths[0], ncell[0]) * ncell[1]
    c = (c + cell_coord(x[i, 1], lengths[1], ncell[1])) * ncell[2]
    return c + cell_coord(x[i, 2], lengths[2], ncell[2])


@njit(cache=True)
def neighbour_cell(c: int, o: int, nc: int, periodic: bool) -> int:
    """Cell c + o (o = -1, 0, 1) along an axis of nc cells, wrapped along a periodic axis;
    -1 when it lies beyond a wall or repeats a cell already visited (nc < 3, periodic)."""
    cc = c + o
    if periodic:
        if nc < 3 and (o == 1 or (nc == 1 and o == -1)):
            return -1
        if cc < 0:
            return cc + nc
        return cc - nc if cc >= nc else cc
    if cc < 0 or cc >= nc:
        return -1
    return cc


@njit(cache=True)
def cell_coords(c: int, ncell: np.ndarray) -> tuple[int, int, int]:
    """(ci, cj, ck) of the flat cell index c = (ci ny + cj) nz + ck."""
    return c // (ncell[1] * ncell[2]), (c // ncell[2]) % ncell[1], c % ncell[2]


@njit(cache=True)
def around(ci: int, cj: int, ck: int, t: int, ncell: np.ndarray, periodic: np.ndarray) -> int:
    """The t-th (0..26) of the 27 cells around cell (ci, cj, ck), at the offsets
    (t // 9 - 1, (t // 3) % 3 - 1, t % 3 - 1) (``neighbour_cell``), as a flat index; -1 when there
    is none. Every neighbour search of the package is ``for t in range(27)`` over it."""
    ii = neighbour_cell(ci, t // 9 - 1, ncell[0], periodic[0])
    jj = neighbour_cell(cj, (t // 3) % 3 - 1, ncell[1], periodic[1])
    kk = neighbour_cell(ck, t % 3 - 1, ncell[2], periodic[2])
    if ii < 0 or jj < 0 or kk < 0:
        return -1
    return (ii * ncell[1] + jj) * ncell[2] + kk


@njit(cache=True)
def counting_sort(key: np.ndarray, order: np.ndarray, start: np.ndarray) -> None:
    """Stable counting sort by ``key`` (0 <= key < start.size - 1): bucket b holds
    order[start[b]:start[b + 1]], in index order (serial, integer work only, O(n + buckets); the
    start of each bucket serves as its fill pointer, then is shifted back)."""
    n_buckets = start.size - 1
    start[:] = 0
    for i in range(key.size):
        start[key[i] + 1] += 1
    for b in range(n_buckets):
        start[b + 1] += start[b]
    for i in range(key.size):
        b = key[i]
        order[start[b]] = i
        start[b] += 1
    for b in range(n_buckets, 0, -1):
        start[b] = start[b - 1]
    start[0] = 0


@njit(cache=True)
def sort_into_cells(x: np.ndarray, lengths: np.ndarray, ncell: np.ndarray, cell_of: np.ndarray,
                    cell_start: np.ndarray, cell_order: np.ndarray) -> None:  # fmt: skip
    """Counting sort of the points into cells: cell_of[i] = ``cell_index`` of x[i], and the points
    of cell c are cell_order[cell_start[c]:cell_start[c + 1]] (serial, O(n + cells))."""
    for i in range(x.shape[0]):
        cell_of[i] = cell_index(x, i, lengths, ncell)
    counting_sort(cell_of[:x.shape[0]], cell_order, cell_start)


@njit(cache=True)
def _scan(i: int, x: np.ndarray, radius: np.ndarray, lengths: np.ndarray, periodic: np.ndarray,
          ncell: np.ndarray, reach_pp: float, skin: float, cell_of: np.ndarray,
          cell_start: np.ndarray, cell_order: np.ndarray, nb_index: np.ndarray) -> int:  # fmt: skip
    """Verlet list of particle i: every j != i of the 27 cells around its own with
    |x_j - x_i| < R_i + R_j + reach_pp + skin, in cell order, written into nb_index[i] as far as
    it fits. Returns the list's full length."""
    ci, cj, ck = cell_coords(cell_of[i], ncell)
    cap = nb_index.shape[1]
    cnt = 0
    for t in range(27):
        cc = around(ci, cj, ck, t, ncell, periodic)
        if cc < 0:
            continue
        for p in range(cell_start[cc], cell_start[cc + 1]):
            j = cell_order[p]
            cut = radius[i] + radius[j] + reach_pp + skin
            if j != i and distance2(x, i, x, j, lengths, periodic) < cut * cut:
                if cnt < cap:
                    nb_index[i, cnt] = j
                cnt += 1
    return cnt


@njit(cache=True)
def _fits(nb_need: np.ndarray, cap: int) -> bool:
    for i in range(nb_need.shape[0]):
        if nb_need[i] > cap:
            return False
    return True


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
        cnt = _scan(i, x, radius, lengths, periodic, ncell, reach_pp, skin, cell_of, cell_start,
                    cell_order, nb_index)  # fmt: skip
        nb_need[i] = cnt
        nb_count[i] = min(cnt, nb_index.shape[1])
    return _fits(nb_need, nb_index.shape[1])


build_neighbours, build_neighbours_serial = parallel_and_serial(build_neighbours)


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
        for s in range(nb_count[i]):
            nb_disp[i, s, 0] = nb_disp[i, s, 1] = nb_disp[i, s, 2] = 0.0
        for s in range(old_count[i]):
            d0, d1, d2 = old_disp[i, s, 0], old_disp[i, s, 1], old_disp[i, s, 2]
            if d0 == 0.0 and d1 == 0.0 and d2 == 0.0:
                continue
            j = old_index[i, s]
            for t in range(nb_count[i]):
                if nb_index[i, t] == j:
                    nb_disp[i, t, 0], nb_disp[i, t, 1], nb_disp[i, t, 2] = d0, d1, d2
                    break


carry_history, carry_history_serial = parallel_and_serial(carry_history)


@njit(cache=True, _nrt=True)
def _copy_lists(index: np.ndarray, count: np.ndarray, disp: np.ndarray, to_index: np.ndarray,
                to_count: np.ndarray, to_disp: np.ndarray) -> None:  # fmt: skip
    """to_* <- the lists (an array copy may need a temporary: reference counting on, unlike
    the ``SERIAL_KERNEL`` caller ``integration._substeps``)."""
    to_index[:, :] = index
    to_count[:] = count
    to_disp[:, :, :] = disp


@njit(cache=True, _nrt=True)
def _copy_positions(x: np.ndarray, to: np.ndarray) -> None:
    to[:, :] = x


@njit(cache=True)
def rebuild_lists(x: np.ndarray, radius: np.ndarray, lengths: np.ndarray, periodic: np.ndarray,
                  ncell: np.ndarray, reach_pp: float, skin: float, cell_of: np.ndarray,
                  cell_start: np.ndarray, cell_order: np.ndarray, nb_index: np.ndarray,
                  nb_count: np.ndarray, nb_disp: np.ndarray, nb_need: np.ndarray,
                  old_index: np.ndarray, old_count: np.ndarray, old_disp: np.ndarray,
                  x_ref: np.ndarray, parallel: bool) -> bool:  # fmt: skip
    """New Verlet lists at x (``build_neighbours``, or its serial twin) with the contact history
    carried over from the current ones (``carry_history``), and x_ref <- x. False when a list
    overflowed: the current lists and their history are then left as they were (and nb_need
    says how long the lists must be), for ``ContactState.grow`` and a second call."""
    _copy_lists(nb_index, nb_count, nb_disp, old_index, old_count, old_disp)
    if parallel:
        ok = build_neighbours(x, radius, lengths, periodic, ncell, reach_pp, skin, cell_of,
                              cell_start, cell_order, nb_index, nb_count, nb_need)  # fmt: skip
    else:
        ok = build_neighbours_serial(x, radius, lengths, periodic, ncell, reach_pp, skin,
                                     cell_of, cell_start, cell_order, nb_index, nb_count,
                                     nb_need)  # fmt: skip
    if not ok:
        _copy_lists(old_index, old_count, old_disp, nb_index, nb_count, nb_disp)
        return False
    if parallel:
        carry_history(old_index, old_count, old_disp, nb_index, nb_count, nb_disp)
    else:
        carry_history_serial(old_index, old_count, old_disp, nb_index, nb_count, nb_disp)
    _copy_positions(x, x_ref)
    return True
