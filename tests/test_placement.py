"""Random placement without overlap and settled beds (engine/placement.py)."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from pipebed.engine.contacts import ContactState, max_overlaps
from pipebed.engine.placement import random_positions, settle
from pipebed.engine.rigid import ContactParams, Geometry, Particles

D, L, P = 5e-3, 20e-3, 6e-3  # the paper's pipe (method.md section 8)
D_LARGE, D_SMALL = 1e-3, 0.5e-3


def pipe() -> Geometry:
    return Geometry.pipe(L, P, D)


def counts_for(fractions: list[float], diameters: list[float]) -> list[int]:
    volume = math.pi / 4 * D**2 * L
    return [round(f * volume / (math.pi / 6 * d**3)) for f, d in zip(fractions, diameters,
                                                                      strict=True)]


def pair_gaps(position: np.ndarray, radius: np.ndarray, length_x: float) -> np.ndarray:
    """Surface gaps of all pairs, minimum image along the periodic x."""
    d = position[:, None, :] - position[None, :, :]
    d[..., 0] -= length_x * np.round(d[..., 0] / length_x)
    gap = np.linalg.norm(d, axis=-1) - radius[:, None] - radius[None, :]
    return gap[np.triu_indices(len(radius), 1)]


def test_case3_volume_fractions_without_overlap() -> None:
    diameters = [D_LARGE, D_SMALL]
    counts = counts_for([0.15, 0.04], diameters)
    assert counts == [112, 240]  # method.md section 8
    random_positions(pipe(), diameters, [1, 1], seed=0)  # compile outside the timing
    t0 = time.perf_counter()
    position, species = random_positions(pipe(), diameters, counts, seed=7)
    assert time.perf_counter() - t0 < 2.0
    radius = 0.5 * np.asarray(diameters)[species]
    assert np.bincount(species).tolist() == counts
    fraction = [np.sum(math.pi / 6 * (2 * radius[species == s]) ** 3) / (math.pi / 4 * D**2 * L)
                for s in (0, 1)]  # fmt: skip
    assert fraction == pytest.approx([0.15, 0.04], abs=0.003)
    assert pair_gaps(position, radius, L).min() >= 0.0
    r_c = np.hypot(position[:, 1] - P / 2, position[:, 2] - P / 2)
    assert np.all(r_c + radius <= D / 2)
    assert np.all((position[:, 0] >= 0.0) & (position[:, 0] < L))
    again, species_again = random_positions(pipe(), diameters, counts, seed=7)
    assert np.array_equal(again, position) and np.array_equal(species_again, species)
    other, _ = random_positions(pipe(), diameters, counts, seed=8)
    assert not np.array_equal(other, position)


def test_impossible_request_raises() -> None:
    counts = counts_for([0.6], [D_LARGE])
    with pytest.raises(ValueError, match=r"placed only \d+ of 450"):
        random_positions(pipe(), [D_LARGE], counts, seed=1, max_attempts=2000)


def test_box_placement_keeps_off_walls_and_uses_periodic_images() -> None:
    size = np.array([4e-3, 4e-3, 8e-3])
    geometry = Geometry.box(size, ["z-", "z+"])
    position, species = random_positions(geometry, [D_LARGE, D_SMALL], [15, 40], seed=2,
                                         clearance=1e-5)  # fmt: skip
    radius = 0.5 * np.array([D_LARGE, D_SMALL])[species]
    assert np.all(position[:, 2] - radius >= 1e-5) and np.all(position[:, 2] + radius <= 8e-3)
    d = position[:, None, :] - position[None, :, :]
    d[..., :2] -= size[:2] * np.round(d[..., :2] / size[:2])
    gap = np.linalg.norm(d, axis=-1) - radius[:, None] - radius[None, :]
    assert gap[np.triu_indices(len(radius), 1)].min() >= 1e-5


def settled_bed(length: float, diameters: list[float], counts: list[int], seed: int,
                ) -> tuple[Particles, Geometry, ContactParams, ContactState, object]:
    """Random spheres in a pipe of the paper's diameter, settled in water with the paper's
    collision parameters (method.md sections 6, 8)."""
    geometry = Geometry.pipe(length, P, D)
    position, species = random_positions(geometry, diameters, counts, seed=seed)
    p = Particles.create(position, 0.5 * np.asarray(diameters)[species], 2500.0, species=species)
    params = ContactParams(fluid_dt=8.154e-5, viscosity=1e-3)
    state = ContactState()
    info = settle(p, geometry, params, 1000.0, 1e-3, [0.0, 0.0, -9.81], 1.5, state=state)
    return p, geometry, params, state, info


def assert_bed(p: Particles, geometry: Geometry, params: ContactParams, state: ContactState,
               info: object, overlap: float) -> None:
    assert info.at_rest and info.time < 1.5
    assert info.max_overlap < overlap
    assert max(max_overlaps(p, state, geometry, params)) < overlap
    r_c = np.hypot(p.position[:, 1] - P / 2, p.position[:, 2] - P / 2)
    assert np.all(r_c + p.radius <= D / 2 + overlap * 2 * p.radius)
    assert np.all((p.position[:, 0] >= 0.0) & (p.position[:, 0] < geometry.lengths[0]))
    height = p.position[:, 2] + p.radius - (P - D) / 2
    assert height.max() < 0.6 * D  # a bed on the bottom, nothing left floating
    assert np.abs(p.velocity).max() < 1e-3


def test_settle_300_spheres_into_a_bed() -> None:
    """300 large spheres (13 % of a pipe 3 x case 1's length, near its 15 %) fall in water onto
    the pipe bottom and come to rest; overlaps stay below 1 % of the diameter, every sphere stays
    in the pipe."""
    assert_bed(*settled_bed(3 * L, [D_LARGE], [300], seed=11), overlap=0.01)


@pytest.mark.slow
def test_settle_case3_bidisperse_bed() -> None:
    """Case 3 (112 large + 240 small): the small spheres' contacts are the softest (k_n ~ m_e,
    the contact lasts N dt whatever the size), so under the bed's weight their overlaps reach
    about 1 % of d_S at the paper's N = 8; the bed must still come to rest inside the pipe."""
    counts = counts_for([0.15, 0.04], [D_LARGE, D_SMALL])
    assert_bed(*settled_bed(L, [D_LARGE, D_SMALL], counts, seed=11), overlap=0.02)
