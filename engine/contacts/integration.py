"""The particle update over one RK stage: the sub-steps (34)-(36) with the contact forces, or
their closed form without contacts (method.md section 7; the scheme: ``engine.contacts``).

Small systems run serial twins of the parallel kernels (``SERIAL_BELOW``): each sub-step opens
two parallel regions, whose start costs more than it saves below a few thousand particles. The
choice is made per call from the particle count; Numba's process-wide thread count is left alone.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numba import njit, prange

from pipebed.engine.contacts.forces import compute_forces, compute_forces_serial
from pipebed.engine.contacts.jit import SERIAL_KERNEL, parallel_and_serial
from pipebed.engine.contacts.laws import ContactLaw, law_parameters
from pipebed.engine.contacts.neighbours import min_image, rebuild_lists
from pipebed.engine.contacts.state import ContactState
from pipebed.engine.rigid import ContactParams, Geometry, Particles, Walls

SERIAL_BELOW = 4000
"""Particle count below which the sub-steps run the serial kernels: the switch point of the
former rule of one thread per 2000 particles (serial and parallel timings by particle count:
docs/performance_contacts.md)."""


def use_parallel(n: int) -> bool:
    """Whether n particles run the parallel kernels (``SERIAL_BELOW``, and more than one thread)."""
    return n >= SERIAL_BELOW and numba.get_num_threads() > 1


@njit(cache=True)
def _wrap(x: np.ndarray, i: int, lengths: np.ndarray, periodic: np.ndarray) -> None:
    for a in range(3):
        if periodic[a]:
            x[i, a] -= lengths[a] * math.floor(x[i, a] / lengths[a])


@njit(cache=True, inline="always")
def _predict(
    i: int,
    x: np.ndarray,
    u: np.ndarray,
    w: np.ndarray,
    dv: np.ndarray,
    dw: np.ndarray,
    force: np.ndarray,
    torque: np.ndarray,
    minv: np.ndarray,
    iinv: np.ndarray,
    h: float,
    xp: np.ndarray,
    up: np.ndarray,
    wp: np.ndarray,
    um: np.ndarray,
    wm: np.ndarray,
    x_ref: np.ndarray,
    lengths: np.ndarray,
    periodic: np.ndarray,
    lim2: float,
    moved: np.ndarray,
) -> None:
    """Predictor of particle i: u* = u + du + h F / m, x* = x + h (u + u*) / 2 (wrapped); flags
    a move of more than skin / 2 since the last list build."""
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
    moved[i] = d2 > lim2


@njit(cache=True, inline="always")
def _correct(
    i: int,
    x: np.ndarray,
    u: np.ndarray,
    w: np.ndarray,
    dv: np.ndarray,
    dw: np.ndarray,
    force: np.ndarray,
    torque: np.ndarray,
    fnew: np.ndarray,
    tnew: np.ndarray,
    minv: np.ndarray,
    iinv: np.ndarray,
    h: float,
    lengths: np.ndarray,
    periodic: np.ndarray,
) -> None:
    """Corrector (34)-(36) of particle i after the force evaluation F^q, T^q (fnew, tnew):
    u^q = u^{q-1} + du + (h/2)(F^q + F^{q-1})/m,  x^q = x^{q-1} + (h/2)(u^q + u^{q-1}),
    w^q likewise with T / I; then F^{q-1} <- F^q."""
    for a in range(3):
        un = u[i, a] + dv[i, a] + 0.5 * h * (fnew[i, a] + force[i, a]) * minv[i]
        x[i, a] += 0.5 * h * (u[i, a] + un) * (minv[i] > 0.0)
        u[i, a] = un
        w[i, a] += dw[i, a] + 0.5 * h * (tnew[i, a] + torque[i, a]) * iinv[i]
        force[i, a] = fnew[i, a]
        torque[i, a] = tnew[i, a]
    _wrap(x, i, lengths, periodic)


def correct_and_predict(x: np.ndarray, u: np.ndarray, w: np.ndarray, dv: np.ndarray,
                        dw: np.ndarray, force: np.ndarray, torque: np.ndarray,
                        scratch: np.ndarray, minv: np.ndarray, iinv: np.ndarray, h: float,
                        x_ref: np.ndarray, lengths: np.ndarray, periodic: np.ndarray,
                        lim2: float, moved: np.ndarray, correct: bool, predict: bool
                        ) -> None:  # fmt: skip
    """Corrector (34)-(36) of the sub-step just evaluated (``_correct``; F^q in scratch[5],
    T^q in scratch[6]), then the predictor of the next sub-step (``_predict``), in parallel."""
    xp, up, wp, um, wm, fnew, tnew = (scratch[0], scratch[1], scratch[2], scratch[3], scratch[4],
                                      scratch[5], scratch[6])  # fmt: skip
    for i in prange(x.shape[0]):
        if correct:
            _correct(i, x, u, w, dv, dw, force, torque, fnew, tnew, minv, iinv, h, lengths,
                     periodic)  # fmt: skip
        if predict:
            _predict(i, x, u, w, dv, dw, force, torque, minv, iinv, h, xp, up, wp, um, wm, x_ref,
                     lengths, periodic, lim2, moved)  # fmt: skip


correct_and_predict, correct_and_predict_serial = parallel_and_serial(correct_and_predict)


@njit(cache=True)
def _update(x: np.ndarray, u: np.ndarray, w: np.ndarray, dv: np.ndarray, dw: np.ndarray,
            force: np.ndarray, torque: np.ndarray, scratch: np.ndarray, minv: np.ndarray,
            iinv: np.ndarray, h: float, x_ref: np.ndarray, lengths: np.ndarray,
            periodic: np.ndarray, lim2: float, moved: np.ndarray, correct: bool, predict: bool,
            parallel: bool) -> None:  # fmt: skip
    if parallel:
        correct_and_predict(x, u, w, dv, dw, force, torque, scratch, minv, iinv, h, x_ref,
                            lengths, periodic, lim2, moved, correct, predict)  # fmt: skip
    else:
        correct_and_predict_serial(x, u, w, dv, dw, force, torque, scratch, minv, iinv, h, x_ref,
                                   lengths, periodic, lim2, moved, correct, predict)  # fmt: skip


@njit(**SERIAL_KERNEL)
def _substeps(
    x: np.ndarray,
    u: np.ndarray,
    w: np.ndarray,
    radius: np.ndarray,
    minv: np.ndarray,
    iinv: np.ndarray,
    dv: np.ndarray,
    dw: np.ndarray,
    force: np.ndarray,
    torque: np.ndarray,
    scratch: np.ndarray,
    moved: np.ndarray,
    nb_index: np.ndarray,
    nb_count: np.ndarray,
    nb_disp: np.ndarray,
    old_index: np.ndarray,
    old_count: np.ndarray,
    old_disp: np.ndarray,
    nb_need: np.ndarray,
    wall_disp: np.ndarray,
    x_ref: np.ndarray,
    cell_of: np.ndarray,
    cell_start: np.ndarray,
    cell_order: np.ndarray,
    ncell: np.ndarray,
    lengths: np.ndarray,
    periodic: np.ndarray,
    walls: Walls,
    law: ContactLaw,
    h: float,
    n_sub: int,
    skin: float,
    pairs: bool,
    rebuild: bool,
    parallel: bool,
) -> int:
    """n_sub sub-steps of (34)-(36) (predictor-corrector, see ``engine.contacts``), on the
    parallel kernels or their serial twins (``parallel``).

    dv, dw: per-sub-step fluid increments (zero for fixed particles, minv = iinv = 0 for them);
    force, torque: in: F^{q-1}, out: F^q of the last sub-step. The Verlet lists are rebuilt when a
    particle has moved more than skin/2 since the last build. Returns the number of sub-steps
    done: fewer than n_sub when a rebuilt list overflowed (grow the buffers and call again)."""
    n = x.shape[0]
    xp, up, wp, um, wm, fnew, tnew = (scratch[0], scratch[1], scratch[2], scratch[3], scratch[4],
                                      scratch[5], scratch[6])  # fmt: skip
    lim2 = 0.25 * skin * skin
    _update(x, u, w, dv, dw, force, torque, scratch, minv, iinv, h, x_ref, lengths, periodic,
            lim2, moved, False, True, parallel)  # fmt: skip
    for q in range(n_sub):
        if pairs:
            if not rebuild:
                for i in range(n):
                    if moved[i]:
                        rebuild = True
                        break
            if rebuild:
                if not rebuild_lists(xp, radius, lengths, periodic, ncell, law.reach, skin,
                                     cell_of, cell_start, cell_order, nb_index, nb_count,
                                     nb_disp, nb_need, old_index, old_count, old_disp, x_ref,
                                     parallel):  # fmt: skip
                    return q
                rebuild = False
        if parallel:
            compute_forces(xp, up, wp, um, wm, radius, minv, nb_index, nb_count, nb_disp,
                           wall_disp, lengths, periodic, walls, law, h, fnew, tnew)
        else:
            compute_forces_serial(xp, up, wp, um, wm, radius, minv, nb_index, nb_count, nb_disp,
                                  wall_disp, lengths, periodic, walls, law, h, fnew, tnew)
        _update(x, u, w, dv, dw, force, torque, scratch, minv, iinv, h, x_ref, lengths, periodic,
                lim2, moved, True, q < n_sub - 1, parallel)  # fmt: skip
    return n_sub


def free_motion(particles: Particles, dv: np.ndarray, dw: np.ndarray, dt_stage: float,
                lengths: np.ndarray, periodic: np.ndarray) -> None:  # fmt: skip
    """The particle update without contacts: the trapezoidal rule (34), (35) with the increments
    dv, dw (n, 3) spread evenly over the stage sums in closed form to
    x += dt_stage (u + dv / 2), u += dv, w += dw (free particles only); positions wrapped along
    the ``periodic`` (3,) bool axes of ``lengths``."""
    free = ~particles.fixed
    particles.position[free] += dt_stage * (particles.velocity[free] + 0.5 * dv[free])
    particles.velocity[free] += dv[free]
    particles.angular_velocity[free] += dw[free]
    particles.position[:, periodic] = np.mod(particles.position[:, periodic], lengths[periodic])


def _increments(
    particles: Particles, dv: np.ndarray | None, gravity_dv: np.ndarray | None
) -> np.ndarray:
    n = len(particles)
    total = np.zeros((n, 3)) if dv is None else np.array(dv, dtype=np.float64).reshape(n, 3)
    if gravity_dv is not None:
        total += np.asarray(gravity_dv, dtype=np.float64)
    total[particles.fixed] = 0.0
    return total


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
    """Advances the particles in place over one RK stage of length ``dt_stage`` (= zeta_k dt) in
    ``n_sub`` sub-steps h = dt_stage / n_sub, eqs (34)-(36).

    ``dv_fluid`` / ``dw_fluid`` (n, 3): the velocity / angular-velocity increments over the whole
    stage from the fluid (coupling terms of (3), (4) and net weight), spread evenly over the
    sub-steps; ``gravity_dv`` ((3,) or (n, 3), optional): a further velocity increment over the
    stage (e.g. the net weight when the caller keeps it apart). Contact and lubrication forces
    enter with the Crank-Nicolson average of ``engine.contacts``; ``state.force`` and
    ``state.torque`` hold them at the end. Fixed particles neither move nor rotate (their force
    is still computed). Positions are wrapped along periodic axes. With ``params.enabled``
    false no contact work is done (``free_motion``)."""
    n = len(particles)
    if n == 0 or n_sub < 1:
        return
    dv = _increments(particles, dv_fluid, gravity_dv)
    dw = _increments(particles, dw_fluid, None)
    if not params.enabled:
        free_motion(particles, dv, dw, dt_stage, geometry.lengths, geometry.periodic)
        if state.force.shape[0] == n:
            state.force[:] = 0.0
            state.torque[:] = 0.0
        return
    state.prepare(particles, geometry, params)
    state.dv[:] = dv / n_sub
    state.dw[:] = dw / n_sub
    law = law_parameters(params, float(particles.radius.max()))
    _run_substeps(particles, state, geometry, law, dt_stage / n_sub, n_sub)


def _run_substeps(particles: Particles, state: ContactState, geometry: Geometry, law: ContactLaw,
                  h: float, n_sub: int) -> None:  # fmt: skip
    """Calls the compiled sub-step loop, growing the neighbour lists when they overflow."""
    pairs = len(particles) > 1
    parallel = use_parallel(len(particles))
    walls = geometry.kernel_walls()
    done = 0
    while done < n_sub:
        rebuild = pairs and not state.valid
        step = _substeps(
            particles.position, particles.velocity, particles.angular_velocity, particles.radius,
            state.minv, state.iinv, state.dv, state.dw, state.force, state.torque, state.scratch,
            state.moved, state.nb_index, state.nb_count, state.nb_disp, state.old_index,
            state.old_count, state.old_disp, state.nb_need, state.wall_disp, state.ref_position,
            state.cell_of, state.cell_start, state.cell_order, state.ncell, geometry.lengths,
            geometry.periodic, walls, law, h, n_sub - done, state.skin,
            pairs, rebuild, parallel,
        )  # fmt: skip
        if pairs:
            state.valid = True
        done += step
        if done < n_sub:
            state.grow(int(state.nb_need.max()) + 8)
            state.valid = False
