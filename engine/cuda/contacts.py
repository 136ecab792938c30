"""Collisions and lubrication (method.md section 6) with the particle sub-steps (34)-(36) of
section 7 on the device: ``advance`` has the signature and the semantics of the host
``engine.contacts.integration.advance`` (host NumPy ``Particles`` and ``ContactState`` in, updated
in place out), so a particle model swaps one import.

One call uploads the particle and contact state once (the per-particle arrays as one packed
transfer), runs all n_sub sub-steps on the device without a host synchronisation, and downloads
once at the end. The work of a sub-step, one thread per particle (``*_rows``):

- the Verlet lists rebuilt at the predicted positions when a particle moved more than skin / 2
  since the last build (the device flag ``status[0]``, raised by the predictor): the counting
  sort of ``neighbours.sort_into_cells`` on one thread (``_sort_cells``), each particle's scan of
  ``neighbours._scan`` in the same cell order (``_scan_rows``: the lists, and so the order of
  every force sum, are the CPU's), and the history carried over as in
  ``neighbours.carry_history`` (``_finish_rows``). A list that does not fit puts its sub-step in
  ``status[1]``, the old lists come back and the device stops; the host grows the lists
  (``ContactState.grow``) and goes on from that sub-step, as ``integration._run_substeps`` does;
- the contact and lubrication forces (26)-(29) from each particle's list and the walls, in the
  order of ``forces.compute_forces`` (``_force_rows``);
- the corrector (34)-(36) of the sub-step and the predictor of the next (``_update_rows``).

Two launch shapes run the same rows: up to ``ONE_BLOCK_MAX`` particles a whole stage is one
launch of one block (``_stage_kernel``, ``cuda.syncthreads`` between the parts); above it, five
launches per sub-step over as many blocks as needed (``_sort_kernel``, ``_scan_kernel``,
``_finish_kernel``, which return at once unless a rebuild is due, ``_force_kernel``,
``_update_kernel``). A sub-step's work per thread is a few pairs, so for hundreds of spheres one
block is as fast as many, and case 3's 50 sub-steps cost 1 launch a stage instead of 250.

The force laws (17')-(25), (27) are not ported: the rows call the ``@njit`` scalar functions of
``engine.contacts.laws`` (``contact_force``, ``lubrication_force``, ``cutoff``,
``pipe_curvature``) and ``neighbours`` (``min_image``, ``neighbour_cell``, ``cell_coord``) as
they are. Numba's CUDA target compiles a CPU dispatcher called from a kernel as a device function
of the same Python source (``CUDATypingContext.resolve_value_type``, in numba's built-in target
and in numba-cuda); under the simulator they are plain calls of the CPU code. Checked without a
GPU: every kernel here compiles to PTX for sm_90 with numba-cuda 0.30.4 (``cuda.compile_ptx``),
and ptxas gives ``_stage_kernel`` 118 registers a thread, no spills (so at most 512 threads a
block; ``ONE_BLOCK_THREADS`` = 256). Only the glue that reads arrays (the pair and wall geometry
of ``forces.pair_force``, ``forces.wall_force``, the list scan, the updates) is written here as
device functions: a CPU function cannot take a simulator array.

What stays on the host, and why: the set-up of each call (``ContactState.prepare``: buffer sizes,
the cell grid, 1/m and 1/I; the record ``laws.law_parameters``; the fluid increments), a few
microseconds of NumPy on arrays the caller holds on the host anyway, and the growth of the lists
after an overflow (rare: one more download and upload). The device buffers are kept per
``ContactState`` while the sizes hold. A call moves 8 small arrays up and 4 down (7 after a
rebuild).

What to measure on a real GPU (benchmarks/gpu_check.sh; ``PIPEBED_TEST_GPU=1`` runs
tests/test_cuda_contacts.py there): the device advance against the host one to 1e-12 (the GPU
fuses multiply-adds, so not bit for bit as on the simulator), the time of one stage of case 3
(352 spheres, 50 sub-steps; the host takes about 12 ms on one core) on both launch shapes, and
from that the ``ONE_BLOCK_MAX`` where five launches a sub-step start to pay. The serial sort is
O(n + cells) device work per rebuild: fine for thousands of spheres, worth a parallel sort
beyond.
"""

from __future__ import annotations

import math
import weakref
from typing import Any

import numpy as np
from numba import config, cuda

from pipebed.engine.contacts.integration import _increments
from pipebed.engine.contacts.laws import (
    REACH,
    ContactLaw,
    contact_force,
    cutoff,
    law_parameters,
    lubrication_force,
    pipe_curvature,
)
from pipebed.engine.contacts.neighbours import cell_coord, min_image, neighbour_cell
from pipebed.engine.contacts.state import ContactState
from pipebed.engine.rigid import ContactParams, Geometry, Particles

Array = Any
"""A numba device array (under the CUDA simulator, its NumPy-backed stand-in)."""
Force = tuple[float, float, float, float, float, float, float, float, float]
"""(F, c = n x F_t, new delta_t) of one pair or wall (``forces.pair_force``)."""

THREADS = 128
"""Threads per block on a GPU."""
SIMULATOR_THREADS = 4
"""Threads of the one block a launch runs under the CUDA simulator (each a Python thread)."""


ONE_BLOCK_MAX = 2048
"""Particle count up to which a stage runs as one launch of one block (``_stage_kernel``): the
sub-steps' work per thread is a few pairs, so one block is as fast as many while launches cost
more than the work (to be tuned on a GPU); above it, five launches per sub-step."""
ONE_BLOCK_THREADS = 256
"""Threads of the one block of ``_stage_kernel`` on a GPU."""


def one_block_threads() -> int:
    """Threads of the one block of ``_stage_kernel`` (``SIMULATOR_THREADS`` under the
    simulator)."""
    return SIMULATOR_THREADS if config.ENABLE_CUDASIM else ONE_BLOCK_THREADS


def launch(n: int) -> tuple[int, int]:
    """(blocks, threads) for n indices: one thread each on a GPU; under the simulator one block
    of ``SIMULATOR_THREADS``, which the grid-stride loops spread over all n."""
    if config.ENABLE_CUDASIM:
        return 1, SIMULATOR_THREADS
    return max(1, (n + THREADS - 1) // THREADS), THREADS


# ---- the particle update (34)-(36) and the contact-free closed form -----------------------------
@cuda.jit(device=True)
def _wrap(x: Array, i: int, lengths: Array, periodic: Array) -> None:
    """x_i <- x_i - L floor(x_i / L) along periodic axes (``integration._wrap``)."""
    for a in range(3):
        if periodic[a]:
            x[i, a] -= lengths[a] * math.floor(x[i, a] / lengths[a])


@cuda.jit(device=True)
def _update_rows(start: int, stride: int, x: Array, u: Array, w: Array, dv: Array, dw: Array,
                 force: Array, torque: Array, xp: Array, up: Array, wp: Array, um: Array,
                 wm: Array, fnew: Array, tnew: Array, minv: Array, iinv: Array, h: float,
                 x_ref: Array, lengths: Array, periodic: Array, lim2: float, status: Array,
                 correct: bool, predict: bool) -> None:  # fmt: skip
    """Corrector of the sub-step just evaluated, then the predictor of the next, for particles
    start, start + stride, ... (``integration.correct_and_predict``).

    corrector (34)-(36): u^q = u^{q-1} + du + (h/2)(F^q + F^{q-1})/m,
    x^q = x^{q-1} + (h/2)(u^q + u^{q-1}), w^q = w^{q-1} + dw + (h/2)(T^q + T^{q-1})/I,
    F^{q-1} <- F^q (fnew, tnew);
    predictor: u* = u + du + h F / m, x* = x + h (u + u*) / 2 (wrapped), w* likewise, with the
    mid-step um = (u + u*) / 2, wm = (w + w*) / 2 for the spring increment; a move of more than
    skin / 2 since the last list build (|x* - x_ref|^2 > lim2) raises status[0]."""
    for i in range(start, x.shape[0], stride):
        if correct:
            for a in range(3):
                un = u[i, a] + dv[i, a] + 0.5 * h * (fnew[i, a] + force[i, a]) * minv[i]
                x[i, a] += 0.5 * h * (u[i, a] + un) * (minv[i] > 0.0)
                u[i, a] = un
                w[i, a] += dw[i, a] + 0.5 * h * (tnew[i, a] + torque[i, a]) * iinv[i]
                force[i, a] = fnew[i, a]
                torque[i, a] = tnew[i, a]
            _wrap(x, i, lengths, periodic)
        if predict:
            d2 = 0.0
            for a in range(3):
                up[i, a] = u[i, a] + dv[i, a] + h * force[i, a] * minv[i]
                wp[i, a] = w[i, a] + dw[i, a] + h * torque[i, a] * iinv[i]
                um[i, a] = 0.5 * (u[i, a] + up[i, a])
                wm[i, a] = 0.5 * (w[i, a] + wp[i, a])
                xp[i, a] = x[i, a] + h * um[i, a] * (minv[i] > 0.0)
            _wrap(xp, i, lengths, periodic)
            for a in range(3):
                d = min_image(xp[i, a] - x_ref[i, a], lengths[a], periodic[a])
                d2 += d * d
            if d2 > lim2:
                status[0] = 1


@cuda.jit
def _update_kernel(x: Array, u: Array, w: Array, dv: Array, dw: Array, force: Array,
                   torque: Array, xp: Array, up: Array, wp: Array, um: Array, wm: Array,
                   fnew: Array, tnew: Array, minv: Array, iinv: Array, h: float, x_ref: Array,
                   lengths: Array, periodic: Array, lim2: float, status: Array, correct: bool,
                   predict: bool) -> None:  # fmt: skip
    """``_update_rows`` over all particles, one thread each; returns at once after a list
    overflow (status[1])."""
    if status[1] >= 0:
        return
    _update_rows(cuda.grid(1), cuda.gridsize(1), x, u, w, dv, dw, force, torque, xp, up, wp, um,
                 wm, fnew, tnew, minv, iinv, h, x_ref, lengths, periodic, lim2, status, correct,
                 predict)  # fmt: skip


@cuda.jit(device=True)
def _np_mod(x: float, length: float) -> float:
    """NumPy's ``np.mod`` of floats: fmod, moved into [0, L) (L > 0)."""
    r = math.fmod(x, length)
    if r < 0.0:
        r += length
    elif r == 0.0:
        r = 0.0
    return r


@cuda.jit
def _free_motion_kernel(x: Array, u: Array, w: Array, dv: Array, dw: Array, fixed: Array,
                        dt: float, lengths: Array, periodic: Array) -> None:  # fmt: skip
    """The update without contacts (``integration.free_motion``): the trapezoidal rule (34),
    (35) with the stage increments in closed form, x += dt (u + dv / 2), u += dv, w += dw (free
    particles), then x <- x mod L along periodic axes."""
    start, stride = cuda.grid(1), cuda.gridsize(1)
    for i in range(start, x.shape[0], stride):
        if not fixed[i]:
            for a in range(3):
                x[i, a] += dt * (u[i, a] + 0.5 * dv[i, a])
                u[i, a] += dv[i, a]
                w[i, a] += dw[i, a]
        for a in range(3):
            if periodic[a]:
                x[i, a] = _np_mod(x[i, a], lengths[a])


# ---- the Verlet lists (engine.contacts.neighbours) ---------------------------------------------
@cuda.jit(device=True)
def _cell_index(x: Array, i: int, lengths: Array, ncell: Array) -> int:
    """Flat cell (ci ny + cj) nz + ck of point x[i] (``neighbours.cell_index``)."""
    c = cell_coord(x[i, 0], lengths[0], ncell[0]) * ncell[1]
    c = (c + cell_coord(x[i, 1], lengths[1], ncell[1])) * ncell[2]
    return c + cell_coord(x[i, 2], lengths[2], ncell[2])


@cuda.jit(device=True)
def _sort_cells(x: Array, lengths: Array, ncell: Array, cell_of: Array, cell_start: Array,
                cell_order: Array) -> None:  # fmt: skip
    """The counting sort of ``neighbours.sort_into_cells``, serial: the points of cell c are
    cell_order[cell_start[c]:cell_start[c+1]], in increasing index."""
    n = x.shape[0]
    n_cells = ncell[0] * ncell[1] * ncell[2]
    for c in range(n_cells + 1):
        cell_start[c] = 0
    for i in range(n):
        c = _cell_index(x, i, lengths, ncell)
        cell_of[i] = c
        cell_start[c + 1] += 1
    for c in range(n_cells):
        cell_start[c + 1] += cell_start[c]
    for i in range(n):
        c = cell_of[i]
        cell_order[cell_start[c]] = i
        cell_start[c] += 1
    for c in range(n_cells, 0, -1):
        cell_start[c] = cell_start[c - 1]
    cell_start[0] = 0


@cuda.jit
def _sort_kernel(x: Array, lengths: Array, ncell: Array, cell_of: Array, cell_start: Array,
                 cell_order: Array, status: Array) -> None:  # fmt: skip
    """``_sort_cells`` on one thread when a rebuild is due (status[0]) and no list overflowed."""
    if status[0] == 0 or status[1] >= 0 or cuda.grid(1) != 0:
        return
    _sort_cells(x, lengths, ncell, cell_of, cell_start, cell_order)


@cuda.jit(device=True)
def _distance2(x: Array, a: int, b: int, lengths: Array, periodic: Array) -> float:
    """|x_b - x_a|^2, minimum image (``neighbours.distance2``)."""
    dx = min_image(x[b, 0] - x[a, 0], lengths[0], periodic[0])
    dy = min_image(x[b, 1] - x[a, 1], lengths[1], periodic[1])
    dz = min_image(x[b, 2] - x[a, 2], lengths[2], periodic[2])
    return dx * dx + dy * dy + dz * dz


@cuda.jit(device=True)
def _scan_rows(start: int, stride: int, x: Array, radius: Array, lengths: Array,
               periodic: Array, ncell: Array, reach_pp: float, skin: float, cell_of: Array,
               cell_start: Array, cell_order: Array, nb_index: Array, nb_count: Array,
               nb_disp: Array, old_index: Array, old_count: Array, old_disp: Array,
               nb_need: Array, status: Array, q: int) -> None:  # fmt: skip
    """Verlet lists of particles start, start + stride, ... (``neighbours._scan``): every
    j != i of the 27 cells around its own with |x_j - x_i| < R_i + R_j + reach_pp + skin, in the
    cell order of the CPU, as far as it fits (nb_need: the full length). The current list is
    kept in old_* first; a list that does not fit sets status[1] = q (the sub-step)."""
    cap = nb_index.shape[1]
    for i in range(start, x.shape[0], stride):
        for s in range(cap):
            old_index[i, s] = nb_index[i, s]
            for a in range(3):
                old_disp[i, s, a] = nb_disp[i, s, a]
        old_count[i] = nb_count[i]
        c = cell_of[i]
        ci = c // (ncell[1] * ncell[2])
        cj = (c // ncell[2]) % ncell[1]
        ck = c % ncell[2]
        cnt = 0
        for t in range(27):
            ii = neighbour_cell(ci, t // 9 - 1, ncell[0], periodic[0])
            jj = neighbour_cell(cj, (t // 3) % 3 - 1, ncell[1], periodic[1])
            kk = neighbour_cell(ck, t % 3 - 1, ncell[2], periodic[2])
            if ii < 0 or jj < 0 or kk < 0:
                continue
            cc = (ii * ncell[1] + jj) * ncell[2] + kk
            for p in range(cell_start[cc], cell_start[cc + 1]):
                j = cell_order[p]
                cut = radius[i] + radius[j] + reach_pp + skin
                if j != i and _distance2(x, i, j, lengths, periodic) < cut * cut:
                    if cnt < cap:
                        nb_index[i, cnt] = j
                    cnt += 1
        nb_need[i] = cnt
        nb_count[i] = min(cnt, cap)
        if cnt > cap:
            status[1] = q


@cuda.jit
def _scan_kernel(x: Array, radius: Array, lengths: Array, periodic: Array, ncell: Array,
                 reach_pp: float, skin: float, cell_of: Array, cell_start: Array,
                 cell_order: Array, nb_index: Array, nb_count: Array, nb_disp: Array,
                 old_index: Array, old_count: Array, old_disp: Array, nb_need: Array,
                 status: Array, q: int) -> None:  # fmt: skip
    """``_scan_rows`` over all particles when a rebuild is due (status[0]) and no list
    overflowed."""
    if status[0] == 0 or status[1] >= 0:
        return
    _scan_rows(cuda.grid(1), cuda.gridsize(1), x, radius, lengths, periodic, ncell, reach_pp,
               skin, cell_of, cell_start, cell_order, nb_index, nb_count, nb_disp, old_index,
               old_count, old_disp, nb_need, status, q)  # fmt: skip


@cuda.jit(device=True)
def _finish_rows(start: int, stride: int, x: Array, nb_index: Array, nb_count: Array,
                 nb_disp: Array, old_index: Array, old_count: Array, old_disp: Array,
                 x_ref: Array, overflow: bool) -> None:  # fmt: skip
    """End of a rebuild for particles start, start + stride, ...: after an overflow the old
    lists and their history come back (``neighbours.rebuild_lists``); else each contact's
    delta_t moves to its slot in the new list (``neighbours.carry_history``) and x_ref <- x."""
    cap = nb_index.shape[1]
    for i in range(start, x.shape[0], stride):
        if overflow:
            for s in range(cap):
                nb_index[i, s] = old_index[i, s]
                for a in range(3):
                    nb_disp[i, s, a] = old_disp[i, s, a]
            nb_count[i] = old_count[i]
            continue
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
        for a in range(3):
            x_ref[i, a] = x[i, a]


@cuda.jit
def _finish_kernel(x: Array, nb_index: Array, nb_count: Array, nb_disp: Array, old_index: Array,
                   old_count: Array, old_disp: Array, x_ref: Array, status: Array, q: int
                   ) -> None:  # fmt: skip
    """``_finish_rows`` over all particles after a rebuild at this sub-step q (status[0]; an
    overflow in it: status[1] = q)."""
    if status[0] == 0 or (status[1] >= 0 and status[1] != q):
        return
    _finish_rows(cuda.grid(1), cuda.gridsize(1), x, nb_index, nb_count, nb_disp, old_index,
                 old_count, old_disp, x_ref, status[1] == q)  # fmt: skip


# ---- the forces (engine.contacts.forces) -------------------------------------------------------
@cuda.jit(device=True)
def _pair_velocity(u: Array, w: Array, a: int, b: int, ra: float, rb: float, nx: float,
                   ny: float, nz: float) -> tuple[float, float, float]:  # fmt: skip
    """u_a - u_b + (R_a w_a + R_b w_b) x n (``forces._pair_velocity``)."""
    ox = ra * w[a, 0] + rb * w[b, 0]
    oy = ra * w[a, 1] + rb * w[b, 1]
    oz = ra * w[a, 2] + rb * w[b, 2]
    return (u[a, 0] - u[b, 0] + oy * nz - oz * ny, u[a, 1] - u[b, 1] + oz * nx - ox * nz,
            u[a, 2] - u[b, 2] + ox * ny - oy * nx)  # fmt: skip


@cuda.jit(device=True)
def _wall_velocity(u: Array, w: Array, i: int, ri: float, nx: float, ny: float, nz: float
                   ) -> tuple[float, float, float]:  # fmt: skip
    """u_i + R_i w_i x n (``forces._wall_velocity``)."""
    return (u[i, 0] + ri * (w[i, 1] * nz - w[i, 2] * ny),
            u[i, 1] + ri * (w[i, 2] * nx - w[i, 0] * nz),
            u[i, 2] + ri * (w[i, 0] * ny - w[i, 1] * nx))  # fmt: skip


@cuda.jit(device=True)
def _pair_force(a: int, b: int, x: Array, u: Array, w: Array, um: Array, wm: Array,
                radius: Array, minv: Array, lengths: Array, periodic: Array, law: ContactLaw,
                h: float, dox: float, doy: float, doz: float) -> Force:  # fmt: skip
    """Force of b on a (a < b), eqs (17)-(25) (``forces.pair_force``): n = (x_b - x_a) / d
    (minimum image), gap = d - R_a - R_b; contact (gap < 0): ``laws.contact_force`` with
    m_e = (1/m_a + 1/m_b)^-1 (22) and the mid-step contact-point velocity for the spring;
    else lubrication (17'), (18') with eps = gap / R_mean, beta = min / max radius, prefactor
    6 pi mu max(R_a, R_b). Returns (F on a, c = n x F_t, new delta_t)."""
    z = 0.0
    sinv = minv[a] + minv[b]
    if sinv == 0.0:
        return z, z, z, z, z, z, z, z, z
    ra, rb = radius[a], radius[b]
    rm = 0.5 * (ra + rb)
    eps_dx = cutoff(law.eps_pp_dx, law.cdx_pp, law.q_pp, law.dx, rm)
    reach = ra + rb + (REACH * eps_dx * rm if law.lubrication else 0.0)
    dx = min_image(x[b, 0] - x[a, 0], lengths[0], periodic[0])
    dy = min_image(x[b, 1] - x[a, 1], lengths[1], periodic[1])
    dz = min_image(x[b, 2] - x[a, 2], lengths[2], periodic[2])
    d2 = dx * dx + dy * dy + dz * dz
    if d2 >= reach * reach or d2 == 0.0:
        return z, z, z, z, z, z, z, z, z
    d = math.sqrt(d2)
    nx, ny, nz = dx / d, dy / d, dz / d
    gap = d - ra - rb
    vx, vy, vz = _pair_velocity(u, w, a, b, ra, rb, nx, ny, nz)
    if gap >= 0.0:
        a1 = max(ra, rb)
        un = vx * nx + vy * ny + vz * nz
        c = lubrication_force(gap / rm, eps_dx, False, min(ra, rb) / a1, a1, un, law)
        return c * nx, c * ny, c * nz, z, z, z, z, z, z
    mx, my, mz = _pair_velocity(um, wm, a, b, ra, rb, nx, ny, nz)
    return contact_force(1.0 / sinv, gap, nx, ny, nz, vx, vy, vz, mx, my, mz, law, h, dox, doy,
                         doz)  # fmt: skip


@cuda.jit(device=True)
def _wall_gap(i: int, k: int, x: Array, radius: Array, w_axis: Array, w_pos: Array,
              w_sign: Array, n_planes: int, pipe_r: float, pipe_cy: float, pipe_cz: float
              ) -> tuple[float, float, float, float]:  # fmt: skip
    """Gap and unit normal (particle to wall) of wall object k (``forces.wall_gap``): planes
    first, gap = sign (x_axis - position) - R; then the pipe, gap = R_pipe - |r_c| - R."""
    if k < n_planes:
        axis = w_axis[k]
        sign = w_sign[k]
        gap = sign * (x[i, axis] - w_pos[k]) - radius[i]
        return (gap, -sign if axis == 0 else 0.0, -sign if axis == 1 else 0.0,
                -sign if axis == 2 else 0.0)  # fmt: skip
    ry = x[i, 1] - pipe_cy
    rz = x[i, 2] - pipe_cz
    r = math.sqrt(ry * ry + rz * rz)
    if r == 0.0:
        return pipe_r - radius[i], 0.0, 0.0, 1.0
    return pipe_r - r - radius[i], 0.0, ry / r, rz / r


@cuda.jit(device=True)
def _wall_force(i: int, k: int, x: Array, u: Array, w: Array, um: Array, wm: Array,
                radius: Array, minv: Array, w_axis: Array, w_pos: Array, w_sign: Array,
                n_planes: int, pipe_r: float, pipe_cy: float, pipe_cz: float, law: ContactLaw,
                h: float, dox: float, doy: float, doz: float) -> Force:  # fmt: skip
    """Force of wall object k on particle i, eqs (17), (19)-(25) with m_e = m_i (22)
    (``forces.wall_force``): contact: ``laws.contact_force``; else lubrication (17'), (19),
    eps = gap / R_i, with the concave pipe's kappa (``laws.pipe_curvature``).
    Returns (F, c = n x F_t, new delta_t)."""
    z = 0.0
    if minv[i] == 0.0:
        return z, z, z, z, z, z, z, z, z
    ri = radius[i]
    gap, nx, ny, nz = _wall_gap(i, k, x, radius, w_axis, w_pos, w_sign, n_planes, pipe_r,
                                pipe_cy, pipe_cz)  # fmt: skip
    eps_dx = cutoff(law.eps_pw_dx, law.cdx_pw, law.q_pw, law.dx, ri)
    if gap >= (REACH * eps_dx * ri if law.lubrication else 0.0):
        return z, z, z, z, z, z, z, z, z
    vx, vy, vz = _wall_velocity(u, w, i, ri, nx, ny, nz)
    if gap >= 0.0:
        kappa = 1.0 if k < n_planes else pipe_curvature(ri, pipe_r)
        un = vx * nx + vy * ny + vz * nz
        c = lubrication_force(gap / ri, eps_dx, True, kappa, ri, un, law)
        return c * nx, c * ny, c * nz, z, z, z, z, z, z
    mx, my, mz = _wall_velocity(um, wm, i, ri, nx, ny, nz)
    return contact_force(1.0 / minv[i], gap, nx, ny, nz, vx, vy, vz, mx, my, mz, law, h, dox,
                         doy, doz)  # fmt: skip


@cuda.jit(device=True)
def _force_rows(start: int, stride: int, x: Array, u: Array, w: Array, um: Array, wm: Array,
                radius: Array, minv: Array, nb_index: Array, nb_count: Array, nb_disp: Array,
                wall_disp: Array, n_obj: int, lengths: Array, periodic: Array, w_axis: Array,
                w_pos: Array, w_sign: Array, n_planes: int, pipe_r: float, pipe_cy: float,
                pipe_cz: float, law: ContactLaw, h: float, force: Array, torque: Array
                ) -> None:  # fmt: skip
    """F_i = sum_j (F_n + F_t + dF_lub)_ij + walls, T_i = sum_j R_i (n_ij x F_t,ij) (26)-(29),
    and the new springs, at the predicted state, for particles start, start + stride, ...
    (``forces.compute_forces``, the same order: the list, then the walls). A pair is evaluated
    with the lower index first, so both particles get bit-identical opposite forces and copies
    of delta_t."""
    for i in range(start, x.shape[0], stride):
        fx = fy = fz = 0.0
        tx = ty = tz = 0.0
        ri = radius[i]
        for s in range(nb_count[i]):
            j = nb_index[i, s]
            a = min(i, j)
            b = max(i, j)
            sg = 1.0 if a == i else -1.0
            r = _pair_force(a, b, x, u, w, um, wm, radius, minv, lengths, periodic, law, h,
                            nb_disp[i, s, 0], nb_disp[i, s, 1], nb_disp[i, s, 2])  # fmt: skip
            fx += sg * r[0]
            fy += sg * r[1]
            fz += sg * r[2]
            tx += ri * r[3]
            ty += ri * r[4]
            tz += ri * r[5]
            nb_disp[i, s, 0], nb_disp[i, s, 1], nb_disp[i, s, 2] = r[6], r[7], r[8]
        for k in range(n_obj):
            r = _wall_force(i, k, x, u, w, um, wm, radius, minv, w_axis, w_pos, w_sign, n_planes,
                            pipe_r, pipe_cy, pipe_cz, law, h, wall_disp[i, k, 0],
                            wall_disp[i, k, 1], wall_disp[i, k, 2])  # fmt: skip
            fx += r[0]
            fy += r[1]
            fz += r[2]
            tx += ri * r[3]
            ty += ri * r[4]
            tz += ri * r[5]
            wall_disp[i, k, 0], wall_disp[i, k, 1], wall_disp[i, k, 2] = r[6], r[7], r[8]
        force[i, 0], force[i, 1], force[i, 2] = fx, fy, fz
        torque[i, 0], torque[i, 1], torque[i, 2] = tx, ty, tz


@cuda.jit
def _force_kernel(x: Array, u: Array, w: Array, um: Array, wm: Array, radius: Array,
                  minv: Array, nb_index: Array, nb_count: Array, nb_disp: Array,
                  wall_disp: Array, n_obj: int, lengths: Array, periodic: Array, w_axis: Array,
                  w_pos: Array, w_sign: Array, n_planes: int, pipe_r: float, pipe_cy: float,
                  pipe_cz: float, law: ContactLaw, h: float, force: Array, torque: Array,
                  status: Array) -> None:  # fmt: skip
    """``_force_rows`` over all particles, one thread each. Clears the rebuild flag status[0]
    (the rebuild kernels of this sub-step are done) and counts the rebuild in status[2];
    returns at once after an overflow."""
    if status[1] >= 0:
        return
    start = cuda.grid(1)
    if start == 0:
        status[2] += status[0]
        status[0] = 0
    _force_rows(start, cuda.gridsize(1), x, u, w, um, wm, radius, minv, nb_index, nb_count,
                nb_disp, wall_disp, n_obj, lengths, periodic, w_axis, w_pos, w_sign, n_planes,
                pipe_r, pipe_cy, pipe_cz, law, h, force, torque)  # fmt: skip


@cuda.jit
def _stage_kernel(x: Array, u: Array, w: Array, dv: Array, dw: Array, force: Array,
                  torque: Array, xp: Array, up: Array, wp: Array, um: Array, wm: Array,
                  fnew: Array, tnew: Array, radius: Array, minv: Array, iinv: Array,
                  x_ref: Array, lengths: Array, periodic: Array, ncell: Array, cell_of: Array,
                  cell_start: Array, cell_order: Array, nb_index: Array, nb_count: Array,
                  nb_disp: Array, old_index: Array, old_count: Array, old_disp: Array,
                  nb_need: Array, wall_disp: Array, n_obj: int, w_axis: Array, w_pos: Array,
                  w_sign: Array, n_planes: int, pipe_r: float, pipe_cy: float, pipe_cz: float,
                  law: ContactLaw, h: float, lim2: float, reach_pp: float, skin: float,
                  pairs: bool, n_sub: int, status: Array) -> None:  # fmt: skip
    """All n_sub sub-steps of (34)-(36) in one launch of one block (``ONE_BLOCK_MAX``), its
    threads striding over the particles, with a barrier (``cuda.syncthreads``) wherever the
    launches of the multi-kernel path end: the predictor; then per sub-step the list rebuild
    when status[0] is raised (the serial sort on thread 0, ``_scan_rows``, ``_finish_rows``;
    after an overflow the kernel stops there, status[1] = q), ``_force_rows``, ``_update_rows``.
    The same arithmetic as the multi-kernel path, without its five launches per sub-step."""
    start, stride = cuda.threadIdx.x, cuda.blockDim.x
    _update_rows(start, stride, x, u, w, dv, dw, force, torque, xp, up, wp, um, wm, fnew, tnew,
                 minv, iinv, h, x_ref, lengths, periodic, lim2, status, False, True)  # fmt: skip
    cuda.syncthreads()
    for q in range(n_sub):
        rebuild = pairs and status[0] != 0
        cuda.syncthreads()
        if rebuild:
            if start == 0:
                _sort_cells(xp, lengths, ncell, cell_of, cell_start, cell_order)
            cuda.syncthreads()
            _scan_rows(start, stride, xp, radius, lengths, periodic, ncell, reach_pp, skin,
                       cell_of, cell_start, cell_order, nb_index, nb_count, nb_disp, old_index,
                       old_count, old_disp, nb_need, status, q)  # fmt: skip
            cuda.syncthreads()
            overflow = status[1] >= 0
            _finish_rows(start, stride, xp, nb_index, nb_count, nb_disp, old_index, old_count,
                         old_disp, x_ref, overflow)  # fmt: skip
            if overflow:
                return
            if start == 0:
                status[2] += 1
        if start == 0:
            status[0] = 0
        _force_rows(start, stride, xp, up, wp, um, wm, radius, minv, nb_index, nb_count,
                    nb_disp, wall_disp, n_obj, lengths, periodic, w_axis, w_pos, w_sign,
                    n_planes, pipe_r, pipe_cy, pipe_cz, law, h, fnew, tnew)  # fmt: skip
        cuda.syncthreads()
        _update_rows(start, stride, x, u, w, dv, dw, force, torque, xp, up, wp, um, wm, fnew,
                     tnew, minv, iinv, h, x_ref, lengths, periodic, lim2, status, True,
                     q < n_sub - 1)  # fmt: skip
        cuda.syncthreads()


# ---- the host side ------------------------------------------------------------------------------
X, U, W, DV, DW, FORCE, TORQUE, X_REF, SCALARS = range(9)
"""Slots of the (9, n, 3) particle pack, one transfer each way: position, velocity, angular
velocity, the fluid increments per sub-step, F^{q-1}, T^{q-1}, the positions of the last list
build, and (radius, 1/m, 1/I)."""


class _Device:
    """The device buffers of one ``ContactState`` (kept between calls while the sizes hold):
    the particle pack, the predictor's scratch (xp, up, wp, um, wm, F^q, T^q), the lists and
    their springs, the cell sort, the geometry (``fgeo``: lengths, plane positions and signs;
    ``igeo``: periodic flags, cells per axis, plane axes; the pipe's radius and centre go to the
    kernels as numbers, ``pipe``) and the status (0: rebuild due, 1: sub-step of a list
    overflow or -1, 2: rebuilds in this call)."""

    def __init__(self, n: int, capacity: int, n_obj: int, n_cells: int, n_planes: int) -> None:
        self.shape = (n, capacity, n_obj, n_cells, n_planes)
        planes = max(n_planes, 1)
        self.host = np.zeros((9, n, 3))
        self.pack = cuda.device_array((9, n, 3))
        self.scratch = cuda.device_array((7, n, 3))
        self.nb_index = cuda.device_array((n, capacity), dtype=np.int32)
        self.nb_count = cuda.device_array(n, dtype=np.int32)
        self.nb_disp = cuda.device_array((n, capacity, 3))
        self.old_index = cuda.device_array((n, capacity), dtype=np.int32)
        self.old_count = cuda.device_array(n, dtype=np.int32)
        self.old_disp = cuda.device_array((n, capacity, 3))
        self.nb_need = cuda.device_array(n, dtype=np.int32)
        self.wall_disp = cuda.device_array((n, max(n_obj, 1), 3))
        self.cell_of = cuda.device_array(n, dtype=np.int64)
        self.cell_order = cuda.device_array(n, dtype=np.int64)
        self.cell_start = cuda.device_array(n_cells + 1, dtype=np.int64)
        self.fgeo = cuda.device_array(3 + 2 * planes)
        self.igeo = cuda.device_array(6 + planes, dtype=np.int64)
        self.status = cuda.device_array(3, dtype=np.int64)
        self.lengths, self.w_pos = self.fgeo[0:3], self.fgeo[3:3 + planes]
        self.w_sign = self.fgeo[3 + planes:3 + 2 * planes]
        self.periodic, self.ncell, self.w_axis = self.igeo[0:3], self.igeo[3:6], self.igeo[6:]
        self.n_obj, self.n_planes = n_obj, n_planes
        self.pipe = (0.0, 0.0, 0.0)

    def upload(self, particles: Particles, state: ContactState, geometry: Geometry,
               rebuild: bool) -> None:  # fmt: skip
        """The host state onto the device (the status: a rebuild due or not, no overflow)."""
        hp = self.host
        hp[X], hp[U], hp[W] = particles.position, particles.velocity, particles.angular_velocity
        hp[DV], hp[DW], hp[FORCE], hp[TORQUE] = state.dv, state.dw, state.force, state.torque
        hp[X_REF] = state.ref_position
        hp[SCALARS, :, 0], hp[SCALARS, :, 1], hp[SCALARS, :, 2] = (particles.radius, state.minv,
                                                                   state.iinv)  # fmt: skip
        self.pack.copy_to_device(hp)
        self.nb_index.copy_to_device(state.nb_index)
        self.nb_count.copy_to_device(state.nb_count)
        self.nb_disp.copy_to_device(state.nb_disp)
        if self.n_obj:
            self.wall_disp.copy_to_device(state.wall_disp)
        walls = geometry.kernel_walls()
        planes = max(self.n_planes, 1)
        fgeo = np.zeros(3 + 2 * planes)
        igeo = np.zeros(6 + planes, dtype=np.int64)
        fgeo[0:3] = geometry.lengths
        fgeo[3:3 + self.n_planes] = walls.position
        fgeo[3 + planes:3 + planes + self.n_planes] = walls.sign
        igeo[0:3], igeo[3:6] = geometry.periodic, state.ncell
        igeo[6:6 + self.n_planes] = walls.axis
        self.fgeo.copy_to_device(fgeo)
        self.igeo.copy_to_device(igeo)
        self.pipe = (float(walls.pipe_radius), float(walls.pipe_centre_y),
                     float(walls.pipe_centre_z))  # fmt: skip
        self.status.copy_to_device(np.array([1 if rebuild else 0, -1, 0], dtype=np.int64))

    def download(self, particles: Particles, state: ContactState) -> np.ndarray:
        """The state back into the host arrays, in place (the lists only when they were rebuilt
        or overflowed). Returns the status."""
        status = self.status.copy_to_host()
        hp = self.pack.copy_to_host(self.host)
        particles.position[...], particles.velocity[...] = hp[X], hp[U]
        particles.angular_velocity[...] = hp[W]
        state.force[...], state.torque[...], state.ref_position[...] = (hp[FORCE], hp[TORQUE],
                                                                        hp[X_REF])  # fmt: skip
        self.nb_disp.copy_to_host(state.nb_disp)
        if self.n_obj:
            self.wall_disp.copy_to_host(state.wall_disp)
        if status[2] or status[1] >= 0:
            self.nb_index.copy_to_host(state.nb_index)
            self.nb_count.copy_to_host(state.nb_count)
            self.nb_need.copy_to_host(state.nb_need)
        return status


_BUFFERS: weakref.WeakKeyDictionary[ContactState, _Device] = weakref.WeakKeyDictionary()
"""The device buffers of each live ``ContactState``."""


def _device(state: ContactState, geometry: Geometry) -> _Device:
    """The device buffers of ``state``, allocated anew when a size changed."""
    shape = (state.n, state.capacity, state.wall_disp.shape[1], state.cell_start.shape[0] - 1,
             len(geometry.walls))  # fmt: skip
    d = _BUFFERS.get(state)
    if d is None or d.shape != shape:
        d = _BUFFERS[state] = _Device(*shape)
    return d


def _substeps(d: _Device, law: ContactLaw, h: float, n_sub: int, skin: float, pairs: bool
              ) -> None:  # fmt: skip
    """n_sub sub-steps of (34)-(36) on the device (``integration._substeps``), launched without
    a host synchronisation in between; after a list overflow (status[1] = its sub-step) the
    remaining launches return at once."""
    n = d.pack.shape[1]
    blocks, threads = launch(n)
    pk, sc, st = d.pack, d.scratch, d.status
    x, u, w, dv, dw, force, torque, x_ref = (pk[k] for k in range(8))
    scal = pk[SCALARS]
    radius, minv, iinv = scal[:, 0], scal[:, 1], scal[:, 2]
    xp, up, wp, um, wm, fnew, tnew = (sc[k] for k in range(7))
    lim2 = 0.25 * skin * skin
    if n <= ONE_BLOCK_MAX:
        _stage_kernel[1, one_block_threads()](
            x, u, w, dv, dw, force, torque, xp, up, wp, um, wm, fnew, tnew, radius, minv, iinv,
            x_ref, d.lengths, d.periodic, d.ncell, d.cell_of, d.cell_start, d.cell_order,
            d.nb_index, d.nb_count, d.nb_disp, d.old_index, d.old_count, d.old_disp, d.nb_need,
            d.wall_disp, d.n_obj, d.w_axis, d.w_pos, d.w_sign, d.n_planes, *d.pipe, law, h, lim2,
            law.reach, skin, pairs, n_sub, st)  # fmt: skip
        return
    update = (x, u, w, dv, dw, force, torque, xp, up, wp, um, wm, fnew, tnew, minv, iinv, h,
              x_ref, d.lengths, d.periodic, lim2, st)  # fmt: skip
    _update_kernel[blocks, threads](*update, False, True)
    for q in range(n_sub):
        if pairs:
            _sort_kernel[1, 1](xp, d.lengths, d.ncell, d.cell_of, d.cell_start, d.cell_order, st)
            _scan_kernel[blocks, threads](xp, radius, d.lengths, d.periodic, d.ncell, law.reach,
                                          skin, d.cell_of, d.cell_start, d.cell_order,
                                          d.nb_index, d.nb_count, d.nb_disp, d.old_index,
                                          d.old_count, d.old_disp, d.nb_need, st, q)  # fmt: skip
            _finish_kernel[blocks, threads](xp, d.nb_index, d.nb_count, d.nb_disp, d.old_index,
                                            d.old_count, d.old_disp, x_ref, st, q)  # fmt: skip
        _force_kernel[blocks, threads](xp, up, wp, um, wm, radius, minv, d.nb_index, d.nb_count,
                                       d.nb_disp, d.wall_disp, d.n_obj, d.lengths, d.periodic,
                                       d.w_axis, d.w_pos, d.w_sign, d.n_planes, *d.pipe, law, h,
                                       fnew, tnew, st)  # fmt: skip
        _update_kernel[blocks, threads](*update, True, q < n_sub - 1)


def _run_substeps(particles: Particles, state: ContactState, geometry: Geometry, law: ContactLaw,
                  h: float, n_sub: int) -> None:  # fmt: skip
    """Uploads, runs the sub-steps on the device, downloads; after an overflow the lists grow
    on the host and the device goes on from that sub-step (``integration._run_substeps``)."""
    pairs = len(particles) > 1
    done = 0
    while done < n_sub:
        d = _device(state, geometry)
        d.upload(particles, state, geometry, pairs and not state.valid)
        _substeps(d, law, h, n_sub - done, state.skin, pairs)
        overflow = int(d.download(particles, state)[1])
        if pairs:
            state.valid = True
        done += overflow if overflow >= 0 else n_sub - done
        if done < n_sub:
            state.grow(int(state.nb_need.max()) + 8)
            state.valid = False


def _free_motion(particles: Particles, dv: np.ndarray, dw: np.ndarray, dt_stage: float,
                 geometry: Geometry) -> None:  # fmt: skip
    """``integration.free_motion`` on the device (``_free_motion_kernel``)."""
    x = cuda.to_device(particles.position)
    u = cuda.to_device(particles.velocity)
    w = cuda.to_device(particles.angular_velocity)
    blocks, threads = launch(len(particles))
    _free_motion_kernel[blocks, threads](x, u, w, cuda.to_device(dv), cuda.to_device(dw),
                                         cuda.to_device(particles.fixed), dt_stage,
                                         cuda.to_device(geometry.lengths),
                                         cuda.to_device(geometry.periodic))  # fmt: skip
    x.copy_to_host(particles.position)
    u.copy_to_host(particles.velocity)
    w.copy_to_host(particles.angular_velocity)


def advance(
    particles: Particles,
    state: ContactState,
    geometry: Geometry,
    params: ContactParams,
    dv_fluid: np.ndarray | None,
    dw_fluid: np.ndarray | None,
    dt_stage: float,
    n_sub: int,
    gravity_dv: np.ndarray | None = None,
) -> None:
    """``engine.contacts.integration.advance`` on the device: advances the particles in place
    over one RK stage of length ``dt_stage`` in ``n_sub`` sub-steps h = dt_stage / n_sub,
    eqs (34)-(36), with the fluid increments ``dv_fluid``, ``dw_fluid`` (n, 3) over the stage
    (and ``gravity_dv``) spread evenly over the sub-steps; ``state.force`` / ``state.torque``
    hold the contact and lubrication force and torque of the last sub-step. Fixed particles
    neither move nor rotate; positions are wrapped along periodic axes; with ``params.enabled``
    false the contact-free closed form (``integration.free_motion``)."""
    n = len(particles)
    if n == 0 or n_sub < 1:
        return
    dv = _increments(particles, dv_fluid, gravity_dv)
    dw = _increments(particles, dw_fluid, None)
    if not params.enabled:
        _free_motion(particles, dv, dw, dt_stage, geometry)
        if state.force.shape[0] == n:
            state.force[:] = 0.0
            state.torque[:] = 0.0
        return
    state.prepare(particles, geometry, params)
    state.dv[:] = dv / n_sub
    state.dw[:] = dw / n_sub
    law = law_parameters(params, float(particles.radius.max()))
    _run_substeps(particles, state, geometry, law, dt_stage / n_sub, n_sub)
