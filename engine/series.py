"""What the result store holds, in one table: the CF ``units`` and ``long_name`` of every
variable and coordinate, and the series a frame records with how each is computed.

The store writer (engine/store.py, engine/writers.py), the plots (engine/plots.py) and the viewer
(viewer/) all read these tables, so adding a series is one entry of ``SERIES``. A name
with ``{species}`` stands for one series per particle species (``mean_velocity_small``, ...).
Units are UDUNITS strings (``1`` is dimensionless), as CF asks.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .simulation import Simulation
    from .stats import ParticleStatistics


@dataclass(frozen=True)
class Meta:
    """CF metadata of one variable: its ``units`` and ``long_name`` (may hold ``{species}``),
    and for a coordinate its CF ``axis`` (``T``, ``X``, ``Y``, ``Z``)."""

    units: str
    long_name: str
    axis: str = ""

    def attrs(self, species: str = "") -> dict[str, str]:
        out = {"units": self.units, "long_name": self.long_name.format(species=species)}
        if self.axis:
            out["axis"] = self.axis
        return out

    def label(self, species: str = "") -> str:
        """``long_name (units)``, for an axis."""
        return f"{self.long_name.format(species=species)} ({self.units})"


Compute = Callable[["Simulation", "ParticleStatistics | None", int], float]
"""A series' value at a frame from the simulation, its statistics (sampled at this frame; None
without particles) and the species index (of a per-species series; else -1)."""


@dataclass(frozen=True)
class Series:
    """One scalar time series of ``series/``: recorded at every frame."""

    name: str
    meta: Meta
    compute: Compute
    particles: bool = False
    """Recorded only where the scene has particles."""

    @property
    def per_species(self) -> bool:
        return "{species}" in self.name


MEAN_VELOCITY = "mean_velocity_{species}"
"""The per-species mean streamwise velocity (plots and viewer draw it per species)."""
PRESSURE_GRADIENT = "pressure_gradient"
"""The mean streamwise pressure gradient (plots draw it, the run's summary turns its mean into a
friction factor)."""


def _mean_velocity(sim: Simulation, stats: ParticleStatistics | None, s: int) -> float:
    pt = sim.particles
    sel = pt.species == s
    return float(pt.velocity[sel, 0].mean()) if sel.any() else math.nan


def _particle_flux(sim: Simulation, stats: ParticleStatistics | None, s: int) -> float:
    pt = sim.particles
    return float((pt.volume * pt.velocity[:, 0]).sum() / sim.grid.lengths[0])


SERIES: tuple[Series, ...] = (
    Series(PRESSURE_GRADIENT, Meta("Pa/m", "mean streamwise pressure gradient dp/dx"),
           lambda sim, stats, s: sim.pressure_gradient()),
    Series("flow_rate", Meta("m3/s", "volume flow rate along x"),
           lambda sim, stats, s: sim.flow_rate()),
    Series("kinetic_energy", Meta("m2/s2", "fluid kinetic energy per unit mass, box mean"),
           lambda sim, stats, s: sim.kinetic_energy()),
    Series(MEAN_VELOCITY,
           Meta("m/s", "mean streamwise velocity of the {species} particles"),
           _mean_velocity, particles=True),
    Series("bed_height", Meta("m", "bed height above the floor (solid fraction 0.1)"),
           lambda sim, stats, s: stats.bed_height(), particles=True),
    Series("particle_flux", Meta("m3/s", "streamwise particle volume flux"),
           _particle_flux, particles=True),
)

PARTICLE_ARRAYS = ("position", "velocity", "angular_velocity", "hydrodynamic_force")
"""The particle arrays of a frame (``particles/<name>``, each (frame, particle, xyz))."""

FRAME = Meta("s", "simulated time", "T")
"""The index of the ``frame`` (and ``snapshot``) dimension: its simulated time, so that
``series.pressure_gradient.plot()`` draws against time."""
COORDINATES: dict[str, Meta] = {
    "time": Meta("s", "simulated time"),
    "t_star": Meta("1", "bulk time units t U_b / D (0 without a flow)"),
    "step": Meta("1", "time step number"),
    "xyz": Meta("1", "vector component"),
    "species": Meta("1", "particle species"),
    "x": Meta("m", "x of the cell centres", "X"),
    "y": Meta("m", "y of the cell centres", "Y"),
    "z": Meta("m", "z of the cell centres", "Z"),
    "x_face": Meta("m", "x of the cells' upper x faces (where u is)"),
    "y_face": Meta("m", "y of the cells' upper y faces (where v is)"),
    "z_face": Meta("m", "z of the cells' upper z faces (where w is)"),
}
VARIABLES: dict[str, Meta] = {
    "particles/position": Meta("m", "particle centre position"),
    "particles/velocity": Meta("m/s", "particle translational velocity"),
    "particles/angular_velocity": Meta("1/s", "particle angular velocity"),
    "particles/hydrodynamic_force": Meta(
        "N", "force of the fluid on the particle (IBM and internal-fluid terms)"),
    "particles/diameter": Meta("m", "particle diameter"),
    "particles/species": Meta("1", "species of the particle (index into species)"),
    "fields/u": Meta("m/s", "fluid velocity along x (at the x faces)"),
    "fields/v": Meta("m/s", "fluid velocity along y (at the y faces)"),
    "fields/w": Meta("m/s", "fluid velocity along z (at the z faces)"),
    "fields/p": Meta("Pa", "pressure (at the cell centres)"),
    "stats/concentration": Meta("1", "time- and x-averaged solid volume fraction"),
    "stats/streamwise_velocity": Meta(
        "m/s", "time- and x-averaged streamwise particle velocity (chord-weighted)"),
}


def series_names(species: list[str], particles: bool) -> list[str]:
    """The series a scene records, in the order of ``SERIES``."""
    names: list[str] = []
    for entry in SERIES:
        if entry.particles and not particles:
            continue
        names += ([entry.name.format(species=s) for s in species] if entry.per_species
                  else [entry.name])
    return names


def series_values(sim: Simulation, stats: ParticleStatistics | None,
                  species: list[str]) -> dict[str, float]:
    """Every series of the frame ``sim`` is at (``stats`` already sampled at it)."""
    out: dict[str, float] = {}
    for entry in SERIES:
        if entry.particles and sim.particles is None:
            continue
        if entry.per_species:
            for i, s in enumerate(species):
                out[entry.name.format(species=s)] = float(entry.compute(sim, stats, i))
        else:
            out[entry.name] = float(entry.compute(sim, stats, -1))
    return out


def units(name: str) -> str:
    """The units of the series ``name`` (a per-species one by its ``{species}`` pattern, e.g.
    ``MEAN_VELOCITY``)."""
    for entry in SERIES:
        if entry.name == name:
            return entry.meta.units
    raise KeyError(f"no series {name!r} in engine/series.py SERIES")


def series_meta(name: str, species: list[str]) -> tuple[Meta, str]:
    """The metadata of the series ``name`` and the species it is of ('' for none)."""
    for entry in SERIES:
        if not entry.per_species:
            if entry.name == name:
                return entry.meta, ""
            continue
        pattern = re.escape(entry.name).replace(re.escape("{species}"), "(?P<species>.+)")
        match = re.fullmatch(pattern, name)
        if match and match["species"] in species:
            return entry.meta, match["species"]
    raise KeyError(f"no series {name!r} in engine/series.py SERIES")

