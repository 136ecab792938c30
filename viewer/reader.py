"""Reading a result store as it grows: its domain, species and frames (local path or URL)."""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import zarr
import zarr.errors
import zarr.storage

from pipebed.engine.domain import Domain
from pipebed.engine.scene import Scene
from pipebed.engine.store import read_attrs
from pipebed.viewer.geometry import FloatArray, species_colour

#: Most bytes of frames (positions and velocities) the reader keeps from its last chunk.
BLOCK_CACHE_BYTES = 256 * 2**20


# Arrays that name a missing node or an unreadable key: treated as "not there yet".
MISSING = (KeyError, FileNotFoundError, zarr.errors.BaseZarrError)


def domain_from_attrs(attrs: dict[str, Any]) -> Domain:
    """The domain the engine wrote (the root attribute ``domain``, ``Domain.to_attrs``); a store
    without it (written before) gets it from its scene, as the engine derives it; a store with
    neither (not written yet) a unit box until it is."""
    if attrs.get("domain"):
        return Domain.from_attrs(attrs["domain"])
    if attrs.get("scene"):
        return Scene.model_validate(attrs["scene"]).derived().domain
    return Domain("periodic", (1.0, 1.0, 1.0))  # nothing written yet: the viewer waits


@dataclass
class SpeciesInfo:
    """One particle species as the viewer needs it."""

    index: int
    name: str
    diameter: float
    density: float
    colour: tuple[int, int, int]


def species_from_attrs(attrs: dict[str, Any]) -> list[SpeciesInfo]:
    """Species from the scene (names also from the ``species`` root attribute)."""
    scene_species = (attrs.get("scene") or {}).get("species") or []
    names = attrs.get("species") or [
        s.get("name", f"species {i}") for i, s in enumerate(scene_species)
    ]
    by_name = {s.get("name"): s for s in scene_species}
    out = []
    for i, name in enumerate(names):
        name = name if isinstance(name, str) else str(name.get("name", i))
        spec = by_name.get(name, scene_species[i] if i < len(scene_species) else {})
        out.append(
            SpeciesInfo(
                index=i,
                name=name,
                diameter=float(spec.get("diameter", 0.0)),
                density=float(spec.get("density", 0.0)),
                colour=species_colour(i),
            )
        )
    return out


def bulk_velocity(attrs: dict[str, Any]) -> float:
    """The scene's ``flow.bulk_velocity`` (0 for fluid at rest)."""
    flow = (attrs.get("scene") or {}).get("flow") or {}
    return float(flow.get("bulk_velocity") or 0.0)


def reference_length(domain: Domain, species: list[SpeciesInfo]) -> float:
    """D: the pipe diameter, or the largest species' diameter where there is no pipe."""
    if domain.diameter:
        return domain.diameter
    diameters = [s.diameter for s in species if s.diameter > 0]
    return max(diameters) if diameters else float(np.max(domain.lengths))


def reference_velocity(attrs: dict[str, Any], species: list[SpeciesInfo]) -> float:
    """Velocity scale of the bed threshold: U_b, or the gravitational scale without a flow.

    Without a flow the scale is sqrt((rho_p / rho_f - 1) |g| d) of the largest species.
    """
    ub = bulk_velocity(attrs)
    if ub > 0:
        return ub
    scene = attrs.get("scene") or {}
    g = float(np.linalg.norm(scene.get("gravity", (0.0, 0.0, -9.81))))
    rho_f = float((scene.get("fluid") or {}).get("density", 1000.0))
    big = max(species, key=lambda s: s.diameter, default=None)
    if big is None or g == 0 or big.density <= rho_f:
        return 1.0
    return math.sqrt((big.density / rho_f - 1.0) * g * big.diameter)


def shields_numbers(
    attrs: dict[str, Any], species: list[SpeciesInfo], length: float
) -> dict[str, float]:
    """Shields number per species: from the root attribute ``derived``, else computed.

    theta = 8 mu U_b / D / ((rho_p - rho_f) |g| d), the laminar wall shear stress over the
    particles' apparent weight per area.
    """
    given = (attrs.get("derived") or {}).get("shields")  # Derived.shields: species -> theta
    if isinstance(given, dict):
        return {
            s.name: float(given[s.name])
            for s in species
            if isinstance(given.get(s.name), int | float)
        }
    scene = attrs.get("scene") or {}
    fluid = scene.get("fluid") or {}
    rho_f = float(fluid.get("density", 1000.0))
    mu = rho_f * float(fluid.get("kinematic_viscosity", 1.0e-6))
    g = float(np.linalg.norm(scene.get("gravity", (0.0, 0.0, -9.81))))
    ub = bulk_velocity(attrs)
    out = {}
    for s in species:
        weight = (s.density - rho_f) * g * s.diameter
        if ub > 0 and weight > 0:
            out[s.name] = 8.0 * mu * ub / length / weight
    return out


def _open_store(store: str | Path, token: str | None) -> zarr.abc.store.Store:
    """A read-only zarr store for a local path or an HTTP(S) URL (bearer token as a header)."""
    text = str(store)
    if "://" in text:  # HTTP(S), or object storage (credentials from fsspec's configuration)
        options: dict[str, Any] = {}
        if token and text.startswith(("http://", "https://")):
            options["headers"] = {"Authorization": f"Bearer {token}"}
        return zarr.storage.FsspecStore.from_url(
            text.rstrip("/"), storage_options=options, read_only=True
        )
    return zarr.storage.LocalStore(Path(text), read_only=True)


class StoreReader:
    """Reads a result store as it grows: root attributes, frames, series and maps.

    Array shapes are re-read on :meth:`refresh` (metadata only); the frame count is the least
    of the lengths of ``time`` and ``particles/position`` so that a frame being written is not
    shown before its time stamp is.
    """

    def __init__(self, store: str | Path, token: str | None = None) -> None:
        self.location = str(store)
        if "://" not in self.location and not Path(store).is_dir():
            raise FileNotFoundError(f"no result store at {self.location}")
        self._store = _open_store(store, token)
        self._lock = threading.RLock()
        self.attrs: dict[str, Any] = {}
        self.n_frames = 0
        self.n_particles = 0
        self.diameter: FloatArray = np.zeros(0)
        self.species_id: npt.NDArray[np.int64] = np.zeros(0, dtype=np.int64)
        self._arrays: dict[str, zarr.Array | None] = {}
        self._block: tuple[int, int, np.ndarray, np.ndarray] | None = None
        self.refresh()
        if not self.attrs and "://" in self.location:
            raise FileNotFoundError(f"no result store at {self.location} (not there yet?)")

    def _array(self, path: str) -> zarr.Array | None:
        try:
            arr = zarr.open_array(self._store, path=path, mode="r", zarr_format=3)
        except MISSING:
            return None
        return arr if isinstance(arr, zarr.Array) else None

    def refresh(self) -> bool:
        """Re-read the root attributes and the array shapes; True if the frame count changed."""
        with self._lock:
            try:
                root = zarr.open_group(self._store, mode="r", zarr_format=3, use_consolidated=False)
                self.attrs = read_attrs(root)
            except MISSING:
                self.attrs = {}
            for name in ("time", "step", "particles/position", "particles/velocity"):
                self._arrays[name] = self._array(name)
            if len(self.diameter) == 0:
                diameter = self._array("particles/diameter")
                species = self._array("particles/species")
                if diameter is not None and species is not None and diameter.shape[0]:
                    self.diameter = np.asarray(diameter[:], dtype=np.float64)
                    self.species_id = np.asarray(species[:], dtype=np.int64)
                    self.n_particles = len(self.diameter)
            lengths = [
                a.shape[0]
                for k, a in self._arrays.items()
                if a is not None and k in ("time", "particles/position")
            ]
            n = min(lengths) if len(lengths) == 2 and self.n_particles else 0
            changed = n != self.n_frames
            if n < self.n_frames:  # truncated (a resumed run): cached frames may be stale
                self._block = None
            self.n_frames = n
            return changed

    @property
    def status(self) -> str:
        """The store's ``status`` attribute (``running``, ``finished``, ``failed``) or ''."""
        return str(self.attrs.get("status", ""))

    def _value(self, name: str, frame: int) -> Any:
        arr = self._arrays.get(name)
        if arr is None or frame >= arr.shape[0]:
            return None
        return arr[frame]

    def time(self, frame: int) -> float:
        """Simulated time of a frame (s)."""
        with self._lock:
            value = self._value("time", frame)
        return float(value) if value is not None else float("nan")

    def step(self, frame: int) -> int | None:
        """Step number of a frame, if the store holds ``step``."""
        with self._lock:
            value = self._value("step", frame)
        return int(value) if value is not None else None

    def frame(self, frame: int) -> tuple[FloatArray, FloatArray]:
        """Positions and velocities (n_p, 3) of a frame (velocities zero if absent).

        A store chunks several frames together (the engine: 64), and zarr decodes whole chunks,
        so the frames of the chunk read last are kept, as float32 (up to ``BLOCK_CACHE_BYTES``):
        playing through a chunk reads it once.
        """
        with self._lock:
            block = self._block
            if block is None or not block[0] <= frame < block[1]:
                block = self._read_block(frame)
            start, _, pos, vel = block
            return (
                pos[frame - start].astype(np.float64),
                vel[frame - start].astype(np.float64),
            )

    def _read_block(self, frame: int) -> tuple[int, int, np.ndarray, np.ndarray]:
        pos_arr = self._arrays["particles/position"]
        vel_arr = self._arrays.get("particles/velocity")
        assert pos_arr is not None
        size = pos_arr.chunks[0]
        start = frame - frame % size
        stop = min(start + size, self.n_frames)
        if (stop - start) * 2 * 4 * self.n_particles * 3 > BLOCK_CACHE_BYTES:
            start, stop = frame, frame + 1
        pos = np.asarray(pos_arr[start:stop], dtype=np.float32)
        vel = (
            np.zeros_like(pos)
            if vel_arr is None or vel_arr.shape[0] < stop
            else np.asarray(vel_arr[start:stop], dtype=np.float32)
        )
        self._block = (start, stop, pos, vel)
        return self._block

    def times(self) -> FloatArray:
        """All frame times (s)."""
        with self._lock:
            arr = self._arrays.get("time")
            return (
                np.asarray(arr[: self.n_frames], dtype=np.float64)
                if arr is not None
                else np.zeros(0)
            )

    def series(self, name: str) -> FloatArray | None:
        """``series/<name>`` up to the current frame count, or None if absent."""
        with self._lock:
            arr = self._array(f"series/{name}")
            if arr is None or arr.ndim != 1:
                return None
            n = min(arr.shape[0], self.n_frames)
            return np.asarray(arr[:n], dtype=np.float64)

    def stats(self, name: str) -> FloatArray | None:
        """``stats/<name>`` (species, y, z) or a coordinate (1-D), or None if absent/empty."""
        with self._lock:
            arr = self._array(f"stats/{name}")
            if arr is None or 0 in arr.shape:
                return None
            return np.asarray(arr[...], dtype=np.float64)
