"""The scene document: one pydantic model shared by the engine, the server and the client.

The keys are the public contract of ``shared/interface.md`` section 1 (SI units throughout).
Unknown keys are rejected with their path; cross-field rules (particles that do not fit, overlap,
a time step beyond the stability limit, ...) are reported with the path of the offending key.
The sections and the model are here; the cross-field rules and the stability limits are in
engine/scene_rules.py, parsing, overrides and error lines in engine/scene_text.py (both
re-exported here).
``Scene.derived()`` (engine/derived.py) computes once the numbers a user checks before running:
grid, dx, dt, Re_b, CFL, viscous number, Shields numbers, particle counts, memory and cost.
"""

from __future__ import annotations

import difflib
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    model_validator,
)
from pydantic_core import PydanticCustomError

from .scene_rules import (
    CFL_LIMIT,
    CONTACT_OVERLAP,
    LIGHT_MARGIN,
    MAX_CONTACT_OVERLAP,
    MAX_SCENE_ERRORS,
    MIN_CELLS_PER_DIAMETER,
    RANDOM_CLOSE_PACKING,
    RANDOM_PLACEMENT_LIMIT,
    THIS_HOST,
    VISCOUS_LIMIT,
    check,
    fail,
    sphere_volume,
)
from .scene_text import apply_overrides, format_errors, parse_text, set_values

if TYPE_CHECKING:
    from .derived import Derived

PositiveFloat = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
NonNegativeFloat = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
Vector = tuple[float, float, float]
Face = Literal["x-", "x+", "y-", "y+", "z-", "z+"]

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
            fail(("box_width",), f"box_width {self.width} is smaller than the diameter "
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
                fail(("walls",), f"walls close an axis at both faces: give both {ax}- and "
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
Precision = Literal["float64", "float32"]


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
DEFAULT_PRECISION: Precision = "float64"
"""The fluid's floating-point type unless ``numerics.precision`` says otherwise; no preset sets
it (float32 is a fidelity knob of its own, docs/tradeoff.md)."""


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
    precision: Precision | None = None
    """The fluid fields' type (u, v, w, p, the stage stores and the pressure solve); particles,
    contacts and the store stay float64. None: ``DEFAULT_PRECISION``."""
    device: Literal["cpu", "cuda"] = "cpu"
    """Where the step runs: the CPU (Numba) or one NVIDIA GPU (Numba's CUDA target, engine/cuda);
    "cuda" is refused where this process has no usable GPU (engine/scene_rules.check_device),
    unless the scene is validated with the context ``{THIS_HOST: False}`` (a job server whose
    GPUs may be on other hosts: it checks its own GPU count instead)."""

    @model_validator(mode="after")
    def _one_resolution(self) -> Numerics:
        if self.cells_per_diameter is not None and self.dx is not None:
            fail(("dx",), "give either cells_per_diameter or dx, not both")
        if self.dt is not None and self.cfl is not None:
            fail(("cfl",), "give either dt or cfl, not both")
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
            fail((), "give at least one of run.t_end, run.t_star_end, run.steps")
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
    def _physics(self, info: ValidationInfo) -> Scene:
        check(self, this_host=(info.context or {}).get(THIS_HOST, True))
        return self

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

    def random_counts(self) -> list[int]:
        counts = []
        for s in self.species:
            if s.count is not None:
                counts.append(s.count)
            elif s.volume_fraction is not None:
                counts.append(round(s.volume_fraction * self.domain.fluid_volume
                                    / sphere_volume(s.diameter)))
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


__all__ = [
    "CFL_LIMIT", "CONTACT_OVERLAP", "DEFAULT_FIDELITY", "DEFAULT_PRECISION", "LIGHT_MARGIN",
    "MAX_CONTACT_OVERLAP", "MAX_SCENE_ERRORS", "MIN_CELLS_PER_DIAMETER", "PRESETS",
    "RANDOM_CLOSE_PACKING", "RANDOM_PLACEMENT_LIMIT", "VISCOUS_LIMIT", "BoxDomain", "Collisions",
    "Domain", "Fidelity", "Flow", "Fluid", "Model", "Numerics", "Particle", "PeriodicDomain",
    "PipeDomain", "Precision", "Preset", "Run", "Scene", "Species", "apply_overrides",
    "format_errors", "parse_text", "set_values",
]
