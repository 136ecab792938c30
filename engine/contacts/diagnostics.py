"""Diagnostics of the contact state at the current positions: the energy stored in the springs
and the largest overlaps (the settling and the extremes checks read them)."""

from __future__ import annotations

import numpy as np

from pipebed.engine.contacts.forces import elastic_energy_kernel, max_overlaps_kernel
from pipebed.engine.contacts.integration import use_parallel
from pipebed.engine.contacts.laws import law_parameters, lubrication_reach
from pipebed.engine.contacts.neighbours import rebuild_lists
from pipebed.engine.contacts.state import ContactState
from pipebed.engine.rigid import ContactParams, Geometry, Particles


def ensure_neighbours(
    particles: Particles, state: ContactState, geometry: Geometry, params: ContactParams
) -> None:
    """A valid Verlet list for the current positions (rebuilt, with the contact history carried
    over, if the state has none)."""
    state.prepare(particles, geometry, params)
    if state.valid:
        return
    while not rebuild_lists(
        particles.position, particles.radius, geometry.lengths, geometry.periodic, state.ncell,
        lubrication_reach(params, float(particles.radius.max())), state.skin, state.cell_of,
        state.cell_start, state.cell_order, state.nb_index, state.nb_count, state.nb_disp,
        state.nb_need, state.old_index, state.old_count, state.old_disp, state.ref_position,
        use_parallel(len(particles)),
    ):  # fmt: skip
        state.grow(int(state.nb_need.max()) + 8)
    state.valid = True


def elastic_energy(
    particles: Particles, state: ContactState, geometry: Geometry, params: ContactParams
) -> float:
    """Energy stored in the contact springs, sum (k_n delta_n^2 + k_t |delta_t|^2) / 2 (J)."""
    if len(particles) == 0:
        return 0.0
    ensure_neighbours(particles, state, geometry, params)
    energy = elastic_energy_kernel(
        particles.position, particles.radius, state.minv, state.nb_index, state.nb_count,
        state.nb_disp, state.wall_disp, geometry.lengths, geometry.periodic,
        geometry.kernel_walls(), law_parameters(params, float(particles.radius.max())),
    )  # fmt: skip
    return float(energy)


def max_overlaps(
    particles: Particles, state: ContactState, geometry: Geometry, params: ContactParams
) -> tuple[float, float]:
    """(largest particle-particle overlap over the pair's smaller diameter, largest wall overlap
    over the particle's diameter) at the current positions."""
    n = len(particles)
    if n == 0:
        return 0.0, 0.0
    out = np.zeros((n, 2))
    ensure_neighbours(particles, state, geometry, params)
    max_overlaps_kernel(particles.position, particles.radius, state.nb_index, state.nb_count,
                        geometry.lengths, geometry.periodic, geometry.kernel_walls(),
                        geometry.n_walls, out)  # fmt: skip
    return float(out[:, 0].max()), float(out[:, 1].max())
