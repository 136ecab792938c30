"""The scene document: one pydantic model shared by the engine, the server and the client.

The keys are the public contract of ``shared/interface.md`` section 1 (SI units throughout).
Unknown keys are rejected with their path; cross-field rules (particles that do not fit, overlap,
a time step beyond the stability limit, ...) are reported with the path of the offending key.
``Scene.derived()`` (engine/derived.py) computes once the numbers a user checks before running:
grid, dx, dt, Re_b, CFL, viscous number, Shields numbers, particle counts, memory and cost.
"""

from __future__ import annotations

import difflib
import json
import math
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator
from pydantic_core import PydanticCustomError

if TYPE_CHECKING:
    from .derived import Derived

PositiveFloat = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
NonNegativeFloat = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
Vector = tuple[float, float, float]
Face = Literal["x-", "x+", "y-", "y+", "z-", "z+"]

RANDOM_CLOSE_PACKING = 0.64
"""Upper bound of the total solid fraction of a scene."""
RANDOM_PLACEMENT_LIMIT = 0.27
"""Random sequential addition of spheres jams near 0.38 in bulk and earlier against walls (in
the paper's pipe 30 % already fails); placing at random stops below that."""
CFL_LIMIT = math.sqrt(3.0)
"""Advective limit of low-storage RK3 with central differences: dt sum_i |u_i| / dx <= sqrt(3)."""
VISCOUS_LIMIT = 1.65 / 12.0
"""Viscous limit of RK3 on the 7-point Laplacian: nu dt / dx^2 <= 1.65 / 12 (as CaNS)."""
CONTACT_OVERLAP = 0.1
"""Soft-sphere overlap (over the diameter) that an adapted time step keeps impacts below."""
MAX_CONTACT_OVERLAP = 0.25
"""Overlap above which a fixed time step is refused (the linear contact model breaks down)."""
MIN_CELLS_PER_DIAMETER = 4.0
"""The smallest sphere the IBM resolves: its diameter must exceed the 3-cell support of the
regularised delta. (Measured: paper case 3 at 6 cells per large diameter, i.e. 3 per small one,
runs away at t* = 9-11 with either time step; at 8 and 4 cells it does not.)"""
LIGHT_MARGIN = 2.5
"""Sheared pipe flow with the explicit IBM coupling is unstable for spheres barely heavier than
the fluid on coarse grids (measured, case 1 at Re_b = 920 with collisions off: rho_p / rho_f =
1.2 grows without bound at 6 cells per diameter, 1.5 does not; 1.06 grows at 8 cells and not at
10): a pipe flow needs rho_p / rho_f >= 1 + LIGHT_MARGIN / (d / dx)."""
MAX_SCENE_ERRORS = 20
"""A scene's errors are reported up to this many; the rest are counted in one last error."""


class Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    @model_validator(mode="wrap")
    @classmethod
    def _unknown_keys(cls, data: Any, handler: Any) -> Any:
        """Name the keys meant by a misspelt one (``cells`` -> ``cells_per_diameter``)."""
        try:
            return handler(data)
        except ValidationError as exc:
            errors = exc.errors()
            if not any(e["type"] == "extra_forbidden" and len(e["loc"]) == 1 for e in errors):
                raise
            lines = []
            for err in errors:
                msg = err["msg"]
                if err["type"] == "extra_forbidden" and len(err["loc"]) == 1:
                    msg = _unknown_key_message(str(err["loc"][0]), list(cls.model_fields))
                lines.append(dict(type=PydanticCustomError(err["type"], msg), loc=err["loc"],
                                  input=err.get("input")))
            raise ValidationError.from_exception_data(exc.title, lines) from None


def _unknown_key_message(key: str, known: list[str]) -> str:
    close = difflib.get_close_matches(key, known, n=2, cutoff=0.6)
    close += [k for k in known if k not in close and len(key) > 2 and (key in k or k in key)]
    if close:
        return f"unknown key {key!r}; did you mean {' or '.join(map(repr, close[:2]))}?"
    return f"unknown key {key!r}; the keys here are {', '.join(known)}"


class Fluid(Model):
    density: PositiveFloat
    kinematic_viscosity: PositiveFloat

    @property
    def dynamic_viscosity(self) -> float:
        return self.density * self.kinematic_viscosity


class PipeDomain(Model):
    kind: Literal["pipe"]
    diameter: PositiveFloat
    length: PositiveFloat
    box_width: PositiveFloat | None = None

    @property
    def width(self) -> float:
        return self.box_width if self.box_width is not None else 1.2 * self.diameter

    @property
    def size(self) -> Vector:
        return (self.length, self.width, self.width)

    @property
    def walls(self) -> list[str]:
        return []

    @property
    def fluid_volume(self) -> float:
        return math.pi / 4.0 * self.diameter**2 * self.length

    @model_validator(mode="after")
    def _pipe_fits(self) -> PipeDomain:
        if self.width < self.diameter:
            _fail(("box_width",), f"box_width {self.width} is smaller than the diameter "
                  f"{self.diameter}: the pipe must fit in its box")
        return self


class BoxDomain(Model):
    kind: Literal["box"]
    size: tuple[PositiveFloat, PositiveFloat, PositiveFloat]
    walls: list[Face] = []

    @property
    def fluid_volume(self) -> float:
        return float(np.prod(self.size))

    @model_validator(mode="after")
    def _walls_pair(self) -> BoxDomain:
        for ax in "xyz":
            if (f"{ax}-" in self.walls) != (f"{ax}+" in self.walls):
                _fail(("walls",), f"walls close an axis at both faces: give both {ax}- and "
                      f"{ax}+ (a periodic direction has a single seam), or neither")
        return self


class PeriodicDomain(Model):
    kind: Literal["periodic"]
    size: tuple[PositiveFloat, PositiveFloat, PositiveFloat]

    @property
    def walls(self) -> list[str]:
        return []

    @property
    def fluid_volume(self) -> float:
        return float(np.prod(self.size))


Domain = Annotated[PipeDomain | BoxDomain | PeriodicDomain, Field(discriminator="kind")]


class Flow(Model):
    bulk_velocity: Annotated[float, Field(allow_inf_nan=False)]


class Species(Model):
    name: Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_]+$")]
    diameter: PositiveFloat
    density: PositiveFloat
    volume_fraction: Annotated[float, Field(ge=0.0, lt=1.0)] | None = None
    count: Annotated[int, Field(ge=0)] | None = None


class Particle(Model):
    species: str
    position: Vector
    velocity: Vector = (0.0, 0.0, 0.0)
    angular_velocity: Vector = (0.0, 0.0, 0.0)
    fixed: bool = False


class Collisions(Model):
    friction: NonNegativeFloat = 0.11
    restitution_normal: Annotated[float, Field(gt=0.0, le=1.0)] = 0.97
    restitution_tangential: Annotated[float, Field(gt=0.0, le=1.0)] = 0.34
    stretch_steps: Annotated[int, Field(ge=1)] = 8
    lubrication: bool = True
    enabled: bool = True


Fidelity = Literal["draft", "standard", "paper"]


@dataclass(frozen=True)
class Preset:
    """A named fidelity: what it fixes unless the scene says otherwise."""

    cells_per_diameter: float
    cfl: float
    particle_substeps: int
    forcing_iterations: int
    marker_retraction: float


PRESETS: dict[str, Preset] = {
    "draft": Preset(cells_per_diameter=8, cfl=0.8, particle_substeps=20, forcing_iterations=1,
                    marker_retraction=0.3),
    "standard": Preset(cells_per_diameter=12, cfl=0.6, particle_substeps=30, forcing_iterations=1,
                       marker_retraction=0.3),
    "paper": Preset(cells_per_diameter=16, cfl=0.5, particle_substeps=50, forcing_iterations=1,
                    marker_retraction=0.3),
}
DEFAULT_FIDELITY: Fidelity = "paper"


class Numerics(Model):
    cells_per_diameter: PositiveFloat | None = None
    dx: PositiveFloat | None = None
    dt: PositiveFloat | None = None
    cfl: Annotated[float, Field(gt=0.0)] | None = None
    particle_substeps: Annotated[int, Field(ge=1)] | None = None
    fidelity: Fidelity | None = None
    markers: Annotated[int, Field(ge=4)] | None = None
    marker_retraction: NonNegativeFloat | None = None
    forcing_iterations: Annotated[int, Field(ge=1, le=10)] | None = None

    @model_validator(mode="after")
    def _one_resolution(self) -> Numerics:
        if self.cells_per_diameter is not None and self.dx is not None:
            _fail(("dx",), "give either cells_per_diameter or dx, not both")
        if self.dt is not None and self.cfl is not None:
            _fail(("cfl",), "give either dt or cfl, not both")
        return self

    @property
    def preset(self) -> Preset:
        return PRESETS[self.fidelity or DEFAULT_FIDELITY]


class Run(Model):
    t_end: PositiveFloat | None = None
    t_star_end: PositiveFloat | None = None
    steps: Annotated[int, Field(ge=1)] | None = None
    output_interval: PositiveFloat | None = None
    field_interval: PositiveFloat | None = None
    average_from_t_star: NonNegativeFloat = 0.0
    checkpoint_interval: PositiveFloat = 600.0
    initial: Literal["random", "settled"] = "random"
    seed: Annotated[int, Field(ge=0)] = 0

    @model_validator(mode="after")
    def _stops(self) -> Run:
        if self.t_end is None and self.t_star_end is None and self.steps is None:
            _fail((), "give at least one of run.t_end, run.t_star_end, run.steps")
        return self


class Scene(Model):
    """A validated scene document (``shared/interface.md`` section 1)."""

    name: Annotated[str, Field(min_length=1, max_length=200)] = "scene"
    description: Annotated[str, Field(max_length=10_000)] = ""
    fluid: Fluid
    domain: Domain
    flow: Flow | None = None
    gravity: Vector = (0.0, 0.0, -9.81)
    species: list[Species] = []
    particles: list[Particle] = []
    collisions: Collisions = Collisions()
    numerics: Numerics = Numerics()
    run: Run

    # ---- loading -------------------------------------------------------------------------
    @classmethod
    def from_text(cls, text: str, fmt: Literal["toml", "json"] = "toml",
                  overrides: list[str] | None = None) -> Scene:
        return cls.model_validate(apply_overrides(parse_text(text, fmt), overrides or []))

    @classmethod
    def from_file(cls, path: str | Path, overrides: list[str] | None = None) -> Scene:
        path = Path(path)
        fmt: Literal["toml", "json"] = "json" if path.suffix.lower() == ".json" else "toml"
        return cls.from_text(path.read_text(), fmt, overrides)

    def to_json(self) -> str:
        return self.model_dump_json(exclude_none=True)

    # ---- cross-field rules -----------------------------------------------------------------
    @model_validator(mode="after")
    def _physics(self) -> Scene:
        errors = SceneErrors()
        self._check_flow(errors)
        self._check_species(errors)
        self._check_particles(errors)
        if not errors:
            self._check_resolution(errors)
        if errors:
            raise errors.exception()
        return self

    def _check_flow(self, errors: SceneErrors) -> None:
        if self.flow is None:
            if self.run.t_star_end is not None and self.domain.kind == "pipe":
                errors.append((("run", "t_star_end"),
                               "t_star_end = t U_b / D needs a [flow] table (bulk_velocity)"))
            return
        if self.domain.kind == "box" and {"x-", "x+"} & set(self.domain.walls):
            errors.append((("flow", "bulk_velocity"),
                           "a bulk flow along x needs x periodic: remove the x- and x+ walls"))

    def _check_species(self, errors: SceneErrors) -> None:
        first: dict[str, int] = {}
        for i, s in enumerate(self.species):
            if first.setdefault(s.name, i) != i:
                errors.append((("species", i, "name"), f"species name {s.name!r} repeats"))
            if s.diameter >= self.confinement:
                errors.append((("species", i, "diameter"),
                               f"diameter {s.diameter} m does not fit in the {self.domain.kind} "
                               f"(smallest width {self.confinement} m)"))
            if s.volume_fraction is not None and s.count is not None:
                implied = s.volume_fraction * self.domain.fluid_volume / _sphere_volume(s.diameter)
                if abs(implied - s.count) > 1.0:
                    errors.append((("species", i, "count"),
                                   f"count {s.count} disagrees with volume_fraction "
                                   f"{s.volume_fraction} (= {implied:.1f} particles); give one"))
        n_total = sum(self._random_counts()) + len(self.particles)
        if self.species and n_total > 1 and self.collisions.enabled:
            d_max = max(s.diameter for s in self.species)
            for a, ax in enumerate("xyz"):
                if self.periodic[a] and self.size[a] < 2.25 * d_max:
                    errors.append((("domain", "size") if self.domain.kind != "pipe"
                                   else ("domain", "length"),
                                   f"the periodic length along {ax} ({self.size[a]:.3e} m) must "
                                   f"be at least 2.25 largest diameters ({2.25 * d_max:.3e} m) "
                                   "for the contact search to see each pair once"))
        total = sum(n * _sphere_volume(s.diameter)
                    for n, s in zip(self._random_counts(), self.species, strict=True)
                    ) / self.domain.fluid_volume
        if total > RANDOM_CLOSE_PACKING:
            errors.append((("species",), f"total volume fraction {total:.3f} is above random "
                           f"close packing ({RANDOM_CLOSE_PACKING})"))
        elif total > RANDOM_PLACEMENT_LIMIT:
            errors.append((("species",), f"total volume fraction {total:.3f} is too high to "
                           f"place spheres at random without overlap (limit "
                           f"{RANDOM_PLACEMENT_LIMIT}); lower volume_fraction or count"))

    def _check_particles(self, errors: SceneErrors) -> None:
        """Each hand-placed particle: a known species, inside the fluid, overlapping no earlier
        one. Linear in the number of particles: a cell list of the largest diameter finds the
        candidates, and a particle is reported once (its first overlap), not once per pair."""
        by_name = {s.name: s for s in self.species}
        cells = _CellList(self.size, self.periodic,
                          max((s.diameter for s in self.species), default=1.0))
        centres: list[np.ndarray] = []
        radii: list[float] = []
        for i, p in enumerate(self.particles):
            s = by_name.get(p.species)
            if s is None:
                errors.append((("particles", i, "species"),
                               lambda p=p: _unknown(p.species, "species", list(by_name))))
                continue
            r = s.diameter / 2.0
            c = np.asarray(p.position, dtype=float)
            gap = self.wall_gap(c, r)
            if gap < -1e-9 * r:
                errors.append((("particles", i, "position"),
                               f"particle at {p.position} overlaps a wall or lies outside the "
                               f"fluid (gap {gap:.3e} m)"))
            for j in cells.near(c):
                d = self.minimum_image(c - centres[j])
                if np.linalg.norm(d) < (r + radii[j]) * (1.0 - 1e-9):
                    errors.append((("particles", i, "position"),
                                   f"particle {i} overlaps particle {cells.index[j]}"))
                    break
            cells.add(c, i)
            centres.append(c)
            radii.append(r)

    def _check_resolution(self, errors: SceneErrors) -> None:
        d = self.derived()
        if self.numerics.dt is not None:
            if d.cfl > CFL_LIMIT:
                errors.append((("numerics", "dt"),
                               f"dt = {self.numerics.dt:.3e} s exceeds the advective stability "
                               f"limit: CFL {d.cfl:.2f} > {CFL_LIMIT:.2f} (dt <= "
                               f"{d.dt_advective_limit:.3e} s); lower dt or give numerics.cfl"))
            if d.viscous_number > VISCOUS_LIMIT:
                errors.append((("numerics", "dt"),
                               f"dt = {self.numerics.dt:.3e} s exceeds the viscous stability "
                               f"limit: nu dt / dx^2 = {d.viscous_number:.3f} > "
                               f"{VISCOUS_LIMIT:.3f} (dt <= {d.dt_viscous_limit:.3e} s)"))
            overlap = CONTACT_OVERLAP * self.numerics.dt / d.dt_contact_limit
            if overlap > MAX_CONTACT_OVERLAP:
                errors.append((("numerics", "dt"),
                               f"dt = {self.numerics.dt:.3e} s makes the contact time N dt so "
                               f"long that impacts at the settling speed overlap about "
                               f"{overlap:.2f} of a diameter (> {MAX_CONTACT_OVERLAP}); use dt "
                               f"<= {d.dt_contact_limit:.3e} s, fewer "
                               "collisions.stretch_steps, or give numerics.cfl"))
        elif self.numerics.cfl is not None and self.numerics.cfl > CFL_LIMIT:
            errors.append((("numerics", "cfl"),
                           f"cfl {self.numerics.cfl} is above the RK3 stability limit "
                           f"{CFL_LIMIT:.2f}"))
        d_max = max((sp.diameter for sp in self.species), default=0.0)
        for i, sp in enumerate(self.species):
            if sp.diameter / d.dx < MIN_CELLS_PER_DIAMETER:
                dx_max = sp.diameter / MIN_CELLS_PER_DIAMETER
                errors.append((("species", i, "diameter"),
                               f"species {sp.name!r} spans {sp.diameter / d.dx:.3g} cells per "
                               f"diameter, fewer than the {MIN_CELLS_PER_DIAMETER:g} the IBM "
                               f"needs; refine to dx <= {dx_max:.3e} m (cells_per_diameter >= "
                               f"{d_max / dx_max:.3g})"))
        if self.domain.kind == "pipe" and self.flow is not None:
            for i, sp in enumerate(self.species):
                cells = sp.diameter / d.dx
                need = 1.0 + LIGHT_MARGIN / cells
                ratio = sp.density / self.fluid.density
                if ratio < need:
                    errors.append((("species", i, "density"),
                                   f"density ratio {ratio:.3g} is unstable in a sheared pipe flow "
                                   f"at {cells:.3g} cells per diameter (needs >= {need:.3g}); "
                                   f"use at least {LIGHT_MARGIN / max(ratio - 1.0, 1e-9):.3g} "
                                   "cells per diameter or a heavier species"))
        if any(n < (2 if per else 4) for n, per in zip(d.grid, self.periodic, strict=True)):
            errors.append((("numerics",), f"grid {d.grid} has fewer than 4 cells across a "
                           "bounded direction (2 along a periodic one); refine dx or "
                           "cells_per_diameter"))

    # ---- geometry helpers ------------------------------------------------------------------
    @property
    def size(self) -> Vector:
        return tuple(self.domain.size)  # type: ignore[return-value]

    @property
    def confinement(self) -> float:
        """The smallest width that a sphere must fit through."""
        if self.domain.kind == "pipe":
            return self.domain.diameter
        walls = set(self.domain.walls)
        widths = [self.size[a] for a, ax in enumerate("xyz") if {f"{ax}-", f"{ax}+"} & walls]
        return min(widths) if widths else min(self.size)

    def minimum_image(self, d: np.ndarray) -> np.ndarray:
        size = np.asarray(self.size)
        periodic = np.asarray(self.periodic)
        return np.where(periodic, d - size * np.round(d / size), d)

    @property
    def periodic(self) -> tuple[bool, bool, bool]:
        walls = set(self.domain.walls)
        return tuple(not ({f"{ax}-", f"{ax}+"} & walls) for ax in "xyz")  # type: ignore

    def wall_gap(self, position: np.ndarray, radius: float) -> float:
        """Smallest distance between a sphere's surface and a wall (negative: overlap)."""
        gaps = [np.inf]
        if self.domain.kind == "pipe":
            c = self.domain.width / 2.0
            r = math.hypot(position[1] - c, position[2] - c)
            gaps.append(self.domain.diameter / 2.0 - r - radius)
            gaps.append(position[0] if 0.0 <= position[0] <= self.size[0] else -1.0)
        else:
            for a, ax in enumerate("xyz"):
                inside = 0.0 <= position[a] <= self.size[a]
                if f"{ax}-" in self.domain.walls:
                    gaps.append(position[a] - radius)
                if f"{ax}+" in self.domain.walls:
                    gaps.append(self.size[a] - position[a] - radius)
                if not inside:
                    gaps.append(-1.0)
        return float(min(gaps))

    def _random_counts(self) -> list[int]:
        counts = []
        for s in self.species:
            if s.count is not None:
                counts.append(s.count)
            elif s.volume_fraction is not None:
                counts.append(round(s.volume_fraction * self.domain.fluid_volume
                                    / _sphere_volume(s.diameter)))
            else:
                counts.append(0)
        return counts

    @property
    def reference_length(self) -> float:
        """D in t* = t U_b / D: the pipe diameter, else the largest species' diameter, else the
        smallest box side."""
        if self.domain.kind == "pipe":
            return self.domain.diameter
        if self.species:
            return max(s.diameter for s in self.species)
        return min(self.size)

    def derived(self) -> Derived:
        from .derived import derive  # the numbers follow from the model, not the reverse

        return derive(self)


class SceneErrors:
    """A scene's errors with their key paths: the first MAX_SCENE_ERRORS kept, the rest counted
    (a message may be given as a function, built only when it is kept)."""

    def __init__(self) -> None:
        self.kept: list[tuple[tuple[Any, ...], str]] = []
        self.more = 0

    def append(self, error: tuple[tuple[Any, ...], str | Callable[[], str]]) -> None:
        loc, msg = error
        if len(self.kept) < MAX_SCENE_ERRORS:
            self.kept.append((loc, msg() if callable(msg) else msg))
        else:
            self.more += 1

    def __bool__(self) -> bool:
        return bool(self.kept)

    def exception(self) -> ValidationError:
        errors = list(self.kept)
        if self.more:
            errors.append(((), f"{self.more} more errors not shown; fix the ones above first"))
        return ValidationError.from_exception_data(
            "Scene", [dict(type=PydanticCustomError("scene", msg), loc=loc, input=None)
                      for loc, msg in errors])


class _CellList:
    """Hand-placed particles binned in cubes of the largest diameter (periodic axes wrap), so
    the overlap check looks at the 27 neighbouring cubes only."""

    def __init__(self, size: Vector, periodic: tuple[bool, bool, bool], cell: float) -> None:
        self.counts = [max(1, int(length // cell)) for length in size]
        self.cell = [length / n for length, n in zip(size, self.counts, strict=True)]
        self.periodic = periodic
        self.bins: dict[tuple[int, ...], list[int]] = {}
        self.index: list[int] = []

    def _key(self, c: np.ndarray) -> tuple[int, ...]:
        return tuple(int(math.floor(x / h)) % n if per else min(max(int(math.floor(x / h)), -1), n)
                     for x, h, n, per in zip(c, self.cell, self.counts, self.periodic,
                                             strict=True))

    def near(self, c: np.ndarray) -> list[int]:
        key = self._key(c)
        found: list[int] = []
        seen: set[tuple[int, ...]] = set()
        for off in _OFFSETS:
            k = tuple((key[a] + off[a]) % self.counts[a] if self.periodic[a] else key[a] + off[a]
                      for a in range(3))
            if k not in seen:
                seen.add(k)
                found.extend(self.bins.get(k, ()))
        return found

    def add(self, c: np.ndarray, index: int) -> None:
        self.bins.setdefault(self._key(c), []).append(len(self.index))
        self.index.append(index)


_OFFSETS = [(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)]
MAX_LISTED_NAMES = 8


def _unknown(name: str, what: str, known: list[str]) -> str:
    """'unknown species 'x'', with the closest known names or the first few of them."""
    close = difflib.get_close_matches(name, known, n=3) if len(known) <= 1000 else []
    if close:
        return f"unknown {what} {name!r}; did you mean {', '.join(map(repr, close))}?"
    shown = ", ".join(map(repr, sorted(known)[:MAX_LISTED_NAMES]))
    more = f" and {len(known) - MAX_LISTED_NAMES} more" if len(known) > MAX_LISTED_NAMES else ""
    return f"unknown {what} {name!r}; known: {shown or 'none'}{more}"


def parse_text(text: str, fmt: Literal["toml", "json"]) -> Any:
    """A scene document's data; a nesting too deep to parse is a ValueError like bad syntax.
    JSON's NaN and Infinity literals are refused here (numbers like 1e999 become infinity and
    are refused by the model)."""
    try:
        if fmt == "toml":
            return tomllib.loads(text)
        return json.loads(text, parse_constant=_not_a_number)
    except RecursionError as exc:
        raise ValueError("the document is nested too deeply") from exc


def _not_a_number(name: str) -> float:
    raise ValueError(f"{name} is not a number a scene may hold")


def _sphere_volume(d: float) -> float:
    return math.pi / 6.0 * d**3


def _fail(loc: tuple[Any, ...], msg: str) -> None:
    raise ValidationError.from_exception_data(
        "Scene", [dict(type=PydanticCustomError("scene", msg), loc=loc, input=None)])


def set_values(data: dict[str, Any], values: dict[str, Any]) -> dict[str, Any]:
    """A copy of ``data`` with ``key.path`` entries set; integer parts index lists
    (``species.0.diameter``)."""
    out = json.loads(json.dumps(data))
    for key, value in values.items():
        *parents, last = key.strip().split(".")
        node: Any = out
        for part in parents:
            node = node[int(part)] if isinstance(node, list) else node.setdefault(part, {})
        if isinstance(node, list):
            node[int(last)] = value
        else:
            node[last] = value
    return out


def apply_overrides(data: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Apply ``key.path=value`` overrides (value parsed as TOML, else taken as a string)."""
    values: dict[str, Any] = {}
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"override {item!r} is not of the form key.path=value")
        try:
            values[key.strip()] = tomllib.loads(f"v = {raw.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            values[key.strip()] = raw.strip()
    return set_values(data, values)


def format_errors(exc: ValidationError) -> list[str]:
    """One line per error: ``key.path: message``."""
    lines = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"] if p not in ("pipe", "box", "periodic"))
        lines.append(f"{loc or '(scene)'}: {err['msg']}")
    return lines
