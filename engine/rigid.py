"""Rigid-sphere state, the geometry that bounds the spheres, and the contact parameters.

The particle equations (3), (4) of ``method.md`` are advanced by ``engine.contacts.advance`` with
the sub-steps (34)-(36); this module holds only the data they act on, as plain numpy arrays that
the Numba kernels take directly (conventions: ``docs/conventions.md``, "Particles").
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

CUTOFF_CELLS_PP = 0.45
"""Pair lubrication cut-off h_pp,dx / dx of the smooth switch-on (17') at 8 cells per diameter
(docs/validation_bounce.md, resolved squeeze test)."""
CUTOFF_POWER_PP = 0.63
"""q of h_pp,dx = c dx (N / 8)^q, N cells per (mean) diameter."""
CUTOFF_CELLS_PW = 0.66
"""Wall lubrication cut-off h_pw,dx / dx of (17') at 8 cells per diameter."""
CUTOFF_POWER_PW = 0.42
"""q of h_pw,dx = c dx (N / 8)^q."""
_FACES = {"x-": (0, -1), "x+": (0, 1), "y-": (1, -1), "y+": (1, 1), "z-": (2, -1), "z+": (2, 1)}


@dataclass(eq=False)
class Particles:
    """Structure of arrays for n rigid spheres (SI units).

    ``position`` (n, 3) m, ``velocity`` (n, 3) m/s, ``angular_velocity`` (n, 3) rad/s,
    ``radius`` (n,) m, ``density`` (n,) kg/m3, ``species`` (n,) int32 index into the scene's species
    list, ``fixed`` (n,) bool: held in place (neither moves nor rotates) but still an obstacle.
    """

    position: np.ndarray
    velocity: np.ndarray
    angular_velocity: np.ndarray
    radius: np.ndarray
    density: np.ndarray
    species: np.ndarray
    fixed: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.radius)
        self.position = np.ascontiguousarray(self.position, dtype=np.float64).reshape(n, 3)
        self.velocity = np.ascontiguousarray(self.velocity, dtype=np.float64).reshape(n, 3)
        self.angular_velocity = np.ascontiguousarray(
            self.angular_velocity, dtype=np.float64
        ).reshape(n, 3)
        self.radius = np.ascontiguousarray(self.radius, dtype=np.float64).reshape(n)
        self.density = np.ascontiguousarray(self.density, dtype=np.float64).reshape(n)
        self.species = np.ascontiguousarray(self.species, dtype=np.int32).reshape(n)
        self.fixed = np.ascontiguousarray(self.fixed, dtype=np.bool_).reshape(n)

    @classmethod
    def create(
        cls,
        position: np.ndarray,
        radius: np.ndarray | float,
        density: np.ndarray | float,
        species: np.ndarray | int = 0,
        velocity: np.ndarray | None = None,
        angular_velocity: np.ndarray | None = None,
        fixed: np.ndarray | bool = False,
    ) -> Particles:
        """Particles at ``position`` (n, 3); scalars broadcast, velocities default to rest."""
        position = np.asarray(position, dtype=np.float64).reshape(-1, 3)
        n = len(position)
        return cls(
            position=position.copy(),
            velocity=np.zeros((n, 3)) if velocity is None else np.array(velocity, dtype=float),
            angular_velocity=(
                np.zeros((n, 3)) if angular_velocity is None else np.array(angular_velocity, float)
            ),
            radius=np.broadcast_to(np.asarray(radius, dtype=np.float64), (n,)).copy(),
            density=np.broadcast_to(np.asarray(density, dtype=np.float64), (n,)).copy(),
            species=np.broadcast_to(np.asarray(species, dtype=np.int32), (n,)).copy(),
            fixed=np.broadcast_to(np.asarray(fixed, dtype=np.bool_), (n,)).copy(),
        )

    def __len__(self) -> int:
        return len(self.radius)

    def copy(self) -> Particles:
        """A deep copy."""
        return Particles(
            position=self.position.copy(),
            velocity=self.velocity.copy(),
            angular_velocity=self.angular_velocity.copy(),
            radius=self.radius.copy(),
            density=self.density.copy(),
            species=self.species.copy(),
            fixed=self.fixed.copy(),
        )

    @property
    def volume(self) -> np.ndarray:
        """V_p = 4/3 pi R^3 (n,)."""
        return (4.0 / 3.0) * math.pi * self.radius**3

    @property
    def mass(self) -> np.ndarray:
        """m_p = rho_p V_p (n,)."""
        return self.density * self.volume

    @property
    def inertia(self) -> np.ndarray:
        """I_p = 2/5 m_p R^2 (n,), solid sphere."""
        return 0.4 * self.mass * self.radius**2

    def kinetic_energy(self) -> float:
        """Translational plus rotational kinetic energy of the moving particles, J."""
        free = ~self.fixed
        m = self.mass[free]
        e_t = 0.5 * np.sum(m * np.sum(self.velocity[free] ** 2, axis=1))
        e_r = 0.5 * np.sum(self.inertia[free] * np.sum(self.angular_velocity[free] ** 2, axis=1))
        return float(e_t + e_r)


class Walls(NamedTuple):
    """The walls of a ``Geometry`` as the kernels read them (``Geometry.kernel_walls``): plane
    wall k is x_axis[k] = position[k] with the particles on the side sign[k]; then the pipe along
    x of radius ``pipe_radius`` (0: none) through (``pipe_centre_y``, ``pipe_centre_z``). Wall
    object k < axis.size is a plane, object axis.size the pipe."""

    axis: np.ndarray
    position: np.ndarray
    sign: np.ndarray
    pipe_radius: float
    pipe_centre_y: float
    pipe_centre_z: float


@dataclass(eq=False)
class Geometry:
    """What bounds the particles, in numbers the kernels can take.

    ``lengths`` (3,) box lengths [Lx, Ly, Lz]; ``periodic`` (3,) bool; ``walls`` a list of plane
    walls ``(axis, position, sign)``: the plane x_axis = position with the particles on the side
    ``sign`` (+1: face "y-" is (1, 0.0, +1), the particle above y = 0; -1: face "y+" is
    (1, Ly, -1)); optional pipe along x of radius ``pipe_radius`` (0: none) through
    (``pipe_centre_y``, ``pipe_centre_z``).
    """

    lengths: np.ndarray
    periodic: np.ndarray
    walls: list[tuple[int, float, float]] = field(default_factory=list)
    pipe_radius: float = 0.0
    pipe_centre_y: float = 0.0
    pipe_centre_z: float = 0.0

    def __post_init__(self) -> None:
        self.lengths = np.asarray(self.lengths, dtype=np.float64).reshape(3).copy()
        self.periodic = np.asarray(self.periodic, dtype=np.bool_).reshape(3).copy()
        self.walls = [(int(a), float(p), float(s)) for a, p, s in self.walls]
        for axis, _, sign in self.walls:
            if self.periodic[axis]:
                raise ValueError(f"axis {axis} has a wall and cannot be periodic")
            if sign not in (-1.0, 1.0):
                raise ValueError("wall sign must be +1 or -1")

    @classmethod
    def pipe(cls, length: float, box_width: float, diameter: float) -> Geometry:
        """Pipe of ``diameter`` along x (periodic, ``length``) in a square box of side
        ``box_width``, axis at (box_width/2, box_width/2)."""
        if diameter > box_width:
            raise ValueError("pipe diameter larger than the box")
        return cls(
            lengths=np.array([length, box_width, box_width]),
            periodic=np.array([True, False, False]),
            walls=[],
            pipe_radius=0.5 * diameter,
            pipe_centre_y=0.5 * box_width,
            pipe_centre_z=0.5 * box_width,
        )

    @classmethod
    def box(cls, size: list[float] | np.ndarray, walls: list[str]) -> Geometry:
        """Box [0, size] with plane walls on the named faces ("x-" ... "z+"); an axis with no
        wall on either face is periodic."""
        size = np.asarray(size, dtype=np.float64)
        planes = []
        for face in walls:
            if face not in _FACES:
                raise ValueError(f"unknown wall face {face!r}")
            axis, side = _FACES[face]
            planes.append((axis, 0.0 if side < 0 else float(size[axis]), -float(side)))
        walled = {axis for axis, _, _ in planes}
        periodic = np.array([axis not in walled for axis in range(3)])
        return cls(lengths=size, periodic=periodic, walls=planes)

    @classmethod
    def periodic_box(cls, size: list[float] | np.ndarray) -> Geometry:
        """Triply periodic box."""
        return cls(lengths=np.asarray(size, float), periodic=np.ones(3, dtype=bool))

    def kernel_walls(self) -> Walls:
        """The plane walls and the pipe as the kernels' record (``Walls``)."""
        return Walls(
            axis=np.array([a for a, _, _ in self.walls], dtype=np.int64),
            position=np.array([p for _, p, _ in self.walls], dtype=np.float64),
            sign=np.array([s for _, _, s in self.walls], dtype=np.float64),
            pipe_radius=float(self.pipe_radius),
            pipe_centre_y=float(self.pipe_centre_y),
            pipe_centre_z=float(self.pipe_centre_z),
        )

    @property
    def n_walls(self) -> int:
        """Number of wall objects a particle can touch: the plane walls plus the pipe (if any)."""
        return len(self.walls) + (1 if self.pipe_radius > 0.0 else 0)

    def fluid_volume(self) -> float:
        """Volume available to the particles: the pipe volume, or the box volume."""
        if self.pipe_radius > 0.0:
            return math.pi * self.pipe_radius**2 * float(self.lengths[0])
        return float(np.prod(self.lengths))


class _FieldOrConstructor:
    """``Geometry.periodic`` is both the (3,) flag array of an instance and, on the class, the
    constructor ``Geometry.periodic(size)`` of a triply periodic box (the interface names both)."""

    def __get__(self, obj: Geometry | None, owner: type[Geometry]) -> object:
        if obj is None:
            return owner.periodic_box
        return obj.__dict__["periodic"]

    def __set__(self, obj: Geometry, value: np.ndarray) -> None:
        obj.__dict__["periodic"] = value


Geometry.periodic = _FieldOrConstructor()  # type: ignore[assignment]


@dataclass
class ContactParams:
    """Collision and lubrication parameters (method.md section 6; scene table ``collisions``).

    ``fluid_dt`` is the fluid time step dt of (21): a collision lasts ``stretch_steps * fluid_dt``.
    ``viscosity`` is the fluid's dynamic viscosity mu (Pa s) in the lubrication force (17).
    ``eps_sigma`` is a gap over the radius (the roughness, see ``engine.contacts``). The
    lubrication cut-offs follow the grid: with ``grid_spacing`` dx > 0 they are the gaps
    ``cutoff_gap`` = c dx (N / 8)^q (pairs: ``cutoff_cells_pp``, ``cutoff_power_pp``; walls:
    ``*_pw``), where the resolved IBM force stops following the squeeze flow (measured by
    benchmarks/validate_squeeze.py); with
    dx = 0 (contacts without a fluid) the radius fractions ``eps_pp_dx``, ``eps_pw_dx`` of Costa
    et al. (calibrated at 16 cells per diameter) apply.
    """

    fluid_dt: float
    viscosity: float = 1.0e-3
    friction: float = 0.11
    restitution_normal: float = 0.97
    restitution_tangential: float = 0.34
    stretch_steps: int = 8
    lubrication: bool = True
    enabled: bool = True
    eps_sigma: float = 0.001
    eps_pp_dx: float = 0.025
    eps_pw_dx: float = 0.075
    grid_spacing: float = 0.0
    cutoff_cells_pp: float = CUTOFF_CELLS_PP
    cutoff_cells_pw: float = CUTOFF_CELLS_PW
    cutoff_power_pp: float = CUTOFF_POWER_PP
    cutoff_power_pw: float = CUTOFF_POWER_PW

    def __post_init__(self) -> None:
        if self.fluid_dt <= 0.0:
            raise ValueError("fluid_dt must be positive")
        if not 0.0 < self.restitution_normal <= 1.0 or not 0.0 < self.restitution_tangential <= 1.0:
            raise ValueError("restitution coefficients must lie in (0, 1]")
        if self.stretch_steps < 1:
            raise ValueError("stretch_steps must be at least 1")
        if not 0.0 < self.eps_sigma < min(self.eps_pp_dx, self.eps_pw_dx):
            raise ValueError("need 0 < eps_sigma < eps_pp_dx, eps_pw_dx")
        if self.grid_spacing < 0.0 or self.cutoff_cells_pp <= 0.0 or self.cutoff_cells_pw <= 0.0:
            raise ValueError("grid_spacing must be >= 0 and the cut-offs in cells positive")

    def cutoff_gap(self, wall: bool, radius: float) -> float:
        """The lubrication cut-off gap h_dx = c dx (N / 8)^q (m) for a sphere of ``radius`` R at a
        wall, or a pair of mean radius R (N = 2 R / dx cells per diameter; c, q the measured
        ``cutoff_cells_*``, ``cutoff_power_*``); 0 without a grid."""
        if self.grid_spacing == 0.0:
            return 0.0
        c, q = ((self.cutoff_cells_pw, self.cutoff_power_pw) if wall
                else (self.cutoff_cells_pp, self.cutoff_power_pp))
        return c * self.grid_spacing * (radius / (4.0 * self.grid_spacing)) ** q

    @property
    def contact_time(self) -> float:
        """T_c = N dt, the duration of every dry collision (21)."""
        return self.stretch_steps * self.fluid_dt
