"""The domain of a scene as the grid discretises it: the one description that everything reads.

The grid (periodicity, walls), the particles' bounds (``rigid.Geometry``), the pipe wall's forcing
(``walls.PipeWall``), the statistics (the floor under the bed), the store's ``domain`` attribute,
the viewer and the plots all take these numbers from here instead of working them out again.

Coordinates: x streamwise in [0, Lx], y across, z up (against gravity in the paper's cases); the
box is [0, Lx] x [0, Ly] x [0, Lz] with L = the grid's cell counts times dx. A pipe runs along x
with its axis at the centre of the y-z cross-section of its box.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    from .rigid import Geometry

Kind = Literal["pipe", "box", "periodic"]
FACES = ("x-", "x+", "y-", "y+", "z-", "z+")


@dataclass(frozen=True)
class Domain:
    """``kind`` pipe, box or periodic; ``lengths`` (Lx, Ly, Lz) m of the grid's box; ``walls``
    the faces that are no-slip walls ("x-" ... "z+"; none for a pipe, whose wall is the circle
    of ``diameter`` m about ``centre`` (y, z) m)."""

    kind: Kind
    lengths: tuple[float, float, float]
    walls: tuple[str, ...] = ()
    diameter: float | None = None

    def __post_init__(self) -> None:
        unknown = [f for f in self.walls if f not in FACES]
        if unknown:
            raise ValueError(f"domain.walls: unknown faces {unknown} (faces are {FACES})")
        if (self.kind == "pipe") != (self.diameter is not None):
            raise ValueError("domain.diameter: a pipe has a diameter, and only a pipe")
        if self.kind == "pipe" and self.diameter > min(self.lengths[1:]) * (1.0 + 1e-12):
            raise ValueError(f"domain.diameter {self.diameter} does not fit the box "
                             f"{self.lengths[1]} x {self.lengths[2]}")

    @property
    def periodic(self) -> tuple[bool, bool, bool]:
        """Per axis of the grid's box: no wall face on it. The pipe's box is periodic on all
        three (its wall is immersed: the forcing of (7) holds the fluid outside it at rest)."""
        return tuple(not ({f"{a}-", f"{a}+"} & set(self.walls)) for a in "xyz")  # type: ignore

    @property
    def radius(self) -> float | None:
        return None if self.diameter is None else self.diameter / 2.0

    @property
    def centre(self) -> tuple[float, float]:
        """(y, z) m of the pipe axis (the box's cross-section centre for any kind)."""
        return (self.lengths[1] / 2.0, self.lengths[2] / 2.0)

    def floor(self, vertical: int = 2) -> float:
        """Lowest point of the fluid along axis ``vertical`` (1: y, 2: z), m: the pipe's bottom
        at the axis, or the box's face at 0."""
        if self.kind == "pipe":
            return self.centre[vertical - 1] - self.radius
        return 0.0

    def bottom(self, y: npt.ArrayLike) -> np.ndarray:
        """Height z (m) of the lowest wall at each y: the pipe's circle below its axis, or 0."""
        y = np.asarray(y, dtype=np.float64)
        if self.kind != "pipe":
            return np.zeros_like(y)
        yc, zc = self.centre
        return zc - np.sqrt(np.clip(self.radius**2 - (y - yc) ** 2, 0.0, None))

    @property
    def fluid_volume(self) -> float:
        """m^3 of the fluid: the pipe's cylinder, or the whole box."""
        lx, ly, lz = self.lengths
        if self.kind == "pipe":
            return math.pi / 4.0 * self.diameter**2 * lx
        return lx * ly * lz

    def particle_geometry(self) -> Geometry:
        """The bounds of the particles in the numbers of the contact kernels."""
        from .rigid import Geometry

        if self.kind == "pipe":
            return Geometry.pipe(self.lengths[0], self.lengths[1], self.diameter)
        if self.kind == "box":
            return Geometry.box(list(self.lengths), list(self.walls))
        return Geometry.periodic_box(list(self.lengths))

    def to_attrs(self) -> dict[str, Any]:
        """The store's ``domain`` attribute: the fields, and centre, radius and periodicity for
        readers that do not import the engine."""
        out = asdict(self)
        out.update(lengths=list(self.lengths), walls=list(self.walls),
                   periodic=list(self.periodic), centre=list(self.centre), radius=self.radius)
        return out

    @classmethod
    def from_attrs(cls, attrs: dict[str, Any]) -> Domain:
        """The inverse of :meth:`to_attrs` (the derived entries are recomputed, not read)."""
        return cls(kind=attrs["kind"], lengths=tuple(float(x) for x in attrs["lengths"]),
                   walls=tuple(attrs.get("walls", ())), diameter=attrs.get("diameter"))
