"""On-the-fly statistics of the particles (method.md section 8): cross-section maps and series.

Cross-section maps per species, on the (y, z) cells of the grid, averaged along x exactly: a
sphere of radius a centred at (y_p, z_p) fills a column through (y, z) over the chord
2 sqrt(a^2 - rho^2), rho^2 = (y - y_p)^2 + (z - z_p)^2, so

    concentration(y, z) = sum_p 2 sqrt(a_p^2 - rho_p^2) / L_x                (solid fraction)
    streamwise_velocity(y, z) = sum_p u_p chord_p / sum_p chord_p            (chord-weighted)

sampled at s x s points per cell. Time averages accumulate both sums from ``average_from_t_star``.

Bed height (Kidanemariam & Uhlmann 2014): on the vertical line through the pipe axis (the
cross-section axis closest to gravity), averaged over a central strip one largest diameter wide,
the height above the bottom of the pipe (or box) of the highest point where the total solid
fraction is at least 0.1.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numba import njit, prange

if TYPE_CHECKING:
    from .simulation import Simulation

BED_FRACTION = 0.1
SAMPLES = 3


@njit(parallel=True, cache=True)
def chord_maps(y: np.ndarray, z: np.ndarray, radius: np.ndarray, u: np.ndarray,
               species: np.ndarray, n_species: int, dx: float, length: float, samples: int,
               concentration: np.ndarray, momentum: np.ndarray) -> None:
    """Add each particle's x-integrated solid fraction (and times u_p) to (species, ny, nz)."""
    ny, nz = concentration.shape[1], concentration.shape[2]
    w = 1.0 / (samples * samples * length)
    for j in prange(ny):
        for p in range(y.size):
            a = radius[p]
            lo = int(np.floor((y[p] - a) / dx))
            hi = int(np.floor((y[p] + a) / dx))
            if j < lo or j > hi:
                continue
            s = species[p]
            k0 = max(0, int(np.floor((z[p] - a) / dx)))
            k1 = min(nz - 1, int(np.floor((z[p] + a) / dx)))
            for k in range(k0, k1 + 1):
                acc = 0.0
                for a1 in range(samples):
                    yy = (j + (a1 + 0.5) / samples) * dx - y[p]
                    for a2 in range(samples):
                        zz = (k + (a2 + 0.5) / samples) * dx - z[p]
                        r2 = a * a - yy * yy - zz * zz
                        if r2 > 0.0:
                            acc += 2.0 * np.sqrt(r2)
                concentration[s, j, k] += acc * w
                momentum[s, j, k] += acc * w * u[p]


class ParticleStatistics:
    """Instantaneous and time-averaged cross-section maps and the bed height."""

    def __init__(self, n_species: int, shape_yz: tuple[int, int], dx: float, length: float,
                 vertical: int, strip: float, floor: float) -> None:
        self.n_species, self.dx, self.length = n_species, dx, length
        self.vertical, self.strip, self.floor = vertical, strip, floor
        shape = (n_species, *shape_yz)
        self.concentration = np.zeros(shape)
        self.momentum = np.zeros(shape)
        self.sum_concentration = np.zeros(shape)
        self.sum_momentum = np.zeros(shape)
        self.samples = 0

    @classmethod
    def for_simulation(cls, sim: Simulation) -> ParticleStatistics:
        """Maps over the cross-section of ``sim``'s grid; the bed is measured up from the pipe's
        floor (or the domain's bottom) along gravity, in a strip one large diameter wide."""
        scene = sim.scene
        g = np.asarray(scene.gravity)
        vertical = 2 if abs(g[2]) >= abs(g[1]) else 1
        floor = sim.domain.floor(vertical)
        strip = max(s.diameter for s in scene.species)
        return cls(len(scene.species), sim.grid.shape[1:], sim.grid.dx, sim.grid.lengths[0],
                   vertical, strip, floor)

    def sample(self, position: np.ndarray, velocity: np.ndarray, radius: np.ndarray,
               species: np.ndarray, accumulate: bool) -> None:
        self.concentration[:] = 0.0
        self.momentum[:] = 0.0
        chord_maps(np.ascontiguousarray(position[:, 1]), np.ascontiguousarray(position[:, 2]),
                   radius, np.ascontiguousarray(velocity[:, 0]), species, self.n_species,
                   self.dx, self.length, SAMPLES, self.concentration, self.momentum)
        if accumulate:
            self.sum_concentration += self.concentration
            self.sum_momentum += self.momentum
            self.samples += 1

    def mean_concentration(self) -> np.ndarray:
        return self.sum_concentration / max(self.samples, 1)

    def mean_streamwise_velocity(self) -> np.ndarray:
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.sum_concentration > 0.0,
                            self.sum_momentum / self.sum_concentration, np.nan)

    def bed_height(self) -> float:
        """Height of the top of the bed above the floor (m), from the instantaneous maps."""
        return bed_height(self.concentration.sum(axis=0), self.dx, self.vertical, self.strip,
                          self.floor)

    def state_arrays(self) -> dict[str, np.ndarray]:
        return {"sum_concentration": self.sum_concentration, "sum_momentum": self.sum_momentum,
                "samples": np.array([self.samples])}

    def load_state(self, state: dict[str, np.ndarray]) -> None:
        self.sum_concentration[...] = state["sum_concentration"]
        self.sum_momentum[...] = state["sum_momentum"]
        self.samples = int(state["samples"][0])


def bed_height(total: np.ndarray, dx: float, vertical: int, strip: float, floor: float) -> float:
    """Highest point (above ``floor``) where the strip-averaged solid fraction >= 0.1."""
    profile_2d = total if vertical == 2 else total.T
    n_across = profile_2d.shape[0]
    centre = n_across * dx / 2.0
    across = (np.arange(n_across) + 0.5) * dx
    band = np.abs(across - centre) <= max(strip / 2.0, dx / 2.0)
    profile = profile_2d[band].mean(axis=0)
    heights = (np.arange(profile.size) + 0.5) * dx
    bed = np.nonzero(profile >= BED_FRACTION)[0]
    if bed.size == 0:
        return 0.0
    return float(heights[bed.max()] + dx / 2.0 - floor)
