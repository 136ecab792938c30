"""The scene's cross-field rules (engine/scene.py runs them once its sections are valid):
flow and domain, species, hand-placed particles, and the resolution and time step against the
stability limits; each error carries the key path of the offending key, up to MAX_SCENE_ERRORS.
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np
from pydantic import ValidationError
from pydantic_core import PydanticCustomError

from .contacts.laws import neighbour_distance
from .rigid import ContactParams

if TYPE_CHECKING:
    from .scene import Scene, Vector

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


THIS_HOST = "this_host"
"""Validation context key: False leaves out what only the host that runs the scene can tell
(whether it has a GPU for ``numerics.device = "cuda"``)."""


def check(scene: Scene, this_host: bool = True) -> None:
    """Every cross-field rule; the resolution only once the rest holds (it derives the grid).
    ``this_host``: also whether this process can run the scene's device."""
    errors = SceneErrors()
    check_flow(scene, errors)
    check_species(scene, errors)
    check_particles(scene, errors)
    check_device(scene, errors, this_host)
    if not errors:
        check_resolution(scene, errors)
    if errors:
        raise errors.exception()


def check_flow(scene: Scene, errors: SceneErrors) -> None:
    if scene.flow is None:
        if scene.run.t_star_end is not None and scene.domain.kind == "pipe":
            errors.append((("run", "t_star_end"),
                           "t_star_end = t U_b / D needs a [flow] table (bulk_velocity)"))
        return
    if scene.domain.kind == "box" and {"x-", "x+"} & set(scene.domain.walls):
        errors.append((("flow", "bulk_velocity"),
                       "a bulk flow along x needs x periodic: remove the x- and x+ walls"))

def check_species(scene: Scene, errors: SceneErrors) -> None:
    first: dict[str, int] = {}
    for i, s in enumerate(scene.species):
        if first.setdefault(s.name, i) != i:
            errors.append((("species", i, "name"), f"species name {s.name!r} repeats"))
        if s.diameter >= scene.confinement:
            errors.append((("species", i, "diameter"),
                           f"diameter {s.diameter} m does not fit in the {scene.domain.kind} "
                           f"(smallest width {scene.confinement} m)"))
        if s.volume_fraction is not None and s.count is not None:
            implied = s.volume_fraction * scene.domain.fluid_volume / sphere_volume(s.diameter)
            if abs(implied - s.count) > 1.0:
                errors.append((("species", i, "count"),
                               f"count {s.count} disagrees with volume_fraction "
                               f"{s.volume_fraction} (= {implied:.1f} particles); give one"))
    n_total = sum(scene.random_counts()) + len(scene.particles)
    if scene.species and n_total > 1 and scene.collisions.enabled:
        from .derived import grid_of  # derived imports scene, which runs these rules

        d_max = max(s.diameter for s in scene.species)
        params = ContactParams(fluid_dt=1.0, grid_spacing=grid_of(scene)[0],
                               lubrication=scene.collisions.lubrication)
        shortest = 2.0 * neighbour_distance(params, 0.5 * d_max)
        for a, ax in enumerate("xyz"):
            if scene.periodic[a] and scene.size[a] < shortest:
                errors.append((("domain", "size") if scene.domain.kind != "pipe"
                               else ("domain", "length"),
                               f"the periodic length along {ax} ({scene.size[a]:.3e} m) must "
                               f"be at least twice the contact search distance "
                               f"({shortest:.3e} m = {shortest / d_max:.2f} largest diameters: "
                               "the spheres, their lubrication range and the list skin) for "
                               "the search to see each pair once"))
    total = sum(n * sphere_volume(s.diameter)
                for n, s in zip(scene.random_counts(), scene.species, strict=True)
                ) / scene.domain.fluid_volume
    if total > RANDOM_CLOSE_PACKING:
        errors.append((("species",), f"total volume fraction {total:.3f} is above random "
                       f"close packing ({RANDOM_CLOSE_PACKING})"))
    elif total > RANDOM_PLACEMENT_LIMIT:
        errors.append((("species",), f"total volume fraction {total:.3f} is too high to "
                       f"place spheres at random without overlap (limit "
                       f"{RANDOM_PLACEMENT_LIMIT}); lower volume_fraction or count"))

def check_particles(scene: Scene, errors: SceneErrors) -> None:
    """Each hand-placed particle: a known species, inside the fluid, overlapping no earlier
    one. Linear in the number of particles: a cell list of the largest diameter finds the
    candidates, and a particle is reported once (its first overlap), not once per pair."""
    by_name = {s.name: s for s in scene.species}
    cells = _CellList(scene.size, scene.periodic,
                      max((s.diameter for s in scene.species), default=1.0))
    centres: list[np.ndarray] = []
    radii: list[float] = []
    for i, p in enumerate(scene.particles):
        s = by_name.get(p.species)
        if s is None:
            errors.append((("particles", i, "species"),
                           lambda p=p: _unknown(p.species, "species", list(by_name))))
            continue
        r = s.diameter / 2.0
        c = np.asarray(p.position, dtype=float)
        gap = scene.wall_gap(c, r)
        if gap < -1e-9 * r:
            errors.append((("particles", i, "position"),
                           f"particle at {p.position} overlaps a wall or lies outside the "
                           f"fluid (gap {gap:.3e} m)"))
        for j in cells.near(c):
            d = scene.minimum_image(c - centres[j])
            if np.linalg.norm(d) < (r + radii[j]) * (1.0 - 1e-9):
                errors.append((("particles", i, "position"),
                               f"particle {i} overlaps particle {cells.index[j]}"))
                break
        cells.add(c, i)
        centres.append(c)
        radii.append(r)

def check_device(scene: Scene, errors: SceneErrors, this_host: bool = True) -> None:
    """``numerics.device = "cuda"`` runs the fluid in float64 and needs (``this_host``) Numba's
    CUDA target with a GPU (or its simulator) and CuPy (engine/cuda/device.py says which is
    missing)."""
    if scene.numerics.device != "cuda":
        return
    if scene.numerics.precision == "float32":
        errors.append((("numerics", "precision"), "float32 fields run on the CPU only; the "
                       "'cuda' device steps in float64: leave numerics.precision out"))
    if not this_host:
        return
    from .cuda.device import unavailable_reason  # imports numba.cuda: only for a cuda scene

    reason = unavailable_reason()
    if reason is not None:
        errors.append((("numerics", "device"), f"device 'cuda' cannot run here: {reason}"))


def check_resolution(scene: Scene, errors: SceneErrors) -> None:
    d = scene.derived()
    if scene.numerics.dt is not None:
        if d.cfl > CFL_LIMIT:
            errors.append((("numerics", "dt"),
                           f"dt = {scene.numerics.dt:.3e} s exceeds the advective stability "
                           f"limit: CFL {d.cfl:.2f} > {CFL_LIMIT:.2f} (dt <= "
                           f"{d.dt_advective_limit:.3e} s); lower dt or give numerics.cfl"))
        if d.viscous_number > VISCOUS_LIMIT:
            errors.append((("numerics", "dt"),
                           f"dt = {scene.numerics.dt:.3e} s exceeds the viscous stability "
                           f"limit: nu dt / dx^2 = {d.viscous_number:.3f} > "
                           f"{VISCOUS_LIMIT:.3f} (dt <= {d.dt_viscous_limit:.3e} s)"))
        overlap = CONTACT_OVERLAP * scene.numerics.dt / d.dt_contact_limit
        if overlap > MAX_CONTACT_OVERLAP:
            errors.append((("numerics", "dt"),
                           f"dt = {scene.numerics.dt:.3e} s makes the contact time N dt so "
                           f"long that impacts at the settling speed overlap about "
                           f"{overlap:.2f} of a diameter (> {MAX_CONTACT_OVERLAP}); use dt "
                           f"<= {d.dt_contact_limit:.3e} s, fewer "
                           "collisions.stretch_steps, or give numerics.cfl"))
    elif scene.numerics.cfl is not None and scene.numerics.cfl > CFL_LIMIT:
        errors.append((("numerics", "cfl"),
                       f"cfl {scene.numerics.cfl} is above the RK3 stability limit "
                       f"{CFL_LIMIT:.2f}"))
    d_max = max((sp.diameter for sp in scene.species), default=0.0)
    for i, sp in enumerate(scene.species):
        if sp.diameter / d.dx < MIN_CELLS_PER_DIAMETER:
            dx_max = sp.diameter / MIN_CELLS_PER_DIAMETER
            errors.append((("species", i, "diameter"),
                           f"species {sp.name!r} spans {sp.diameter / d.dx:.3g} cells per "
                           f"diameter, fewer than the {MIN_CELLS_PER_DIAMETER:g} the IBM "
                           f"needs; refine to dx <= {dx_max:.3e} m (cells_per_diameter >= "
                           f"{d_max / dx_max:.3g})"))
    if scene.domain.kind == "pipe" and scene.flow is not None:
        for i, sp in enumerate(scene.species):
            cells = sp.diameter / d.dx
            need = 1.0 + LIGHT_MARGIN / cells
            ratio = sp.density / scene.fluid.density
            if ratio < need:
                errors.append((("species", i, "density"),
                               f"density ratio {ratio:.3g} is unstable in a sheared pipe flow "
                               f"at {cells:.3g} cells per diameter (needs >= {need:.3g}); "
                               f"use at least {LIGHT_MARGIN / max(ratio - 1.0, 1e-9):.3g} "
                               "cells per diameter or a heavier species"))
    if any(n < (2 if per else 4) for n, per in zip(d.grid, scene.periodic, strict=True)):
        errors.append((("numerics",), f"grid {d.grid} has fewer than 4 cells across a "
                       "bounded direction (2 along a periodic one); refine dx or "
                       "cells_per_diameter"))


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


def sphere_volume(d: float) -> float:
    return math.pi / 6.0 * d**3


def fail(loc: tuple[Any, ...], msg: str) -> None:
    """Raise one scene error at the key path ``loc``."""
    raise ValidationError.from_exception_data(
        "Scene", [dict(type=PydanticCustomError("scene", msg), loc=loc, input=None)])
