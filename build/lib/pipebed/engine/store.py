"""The result store: zarr v3, readable with ``xarray.open_zarr`` while it grows.

Layout (``shared/interface.md`` section 2, docs/conventions.md): root ``time``, ``step``
(frame); groups ``particles``, ``series``, ``stats``, ``fields`` and ``checkpoint``. Every array
carries ``dimension_names``.

Never half-written: every write puts the data and the arrays' own metadata first, then publishes
the whole hierarchy's metadata at once as zarr's consolidated metadata in the root
``zarr.json`` (one file, replaced atomically by zarr's local store). A reader that opens the
store with its consolidated metadata (xarray's default) therefore sees one frame count in every
array, whatever the writer is doing, and a writer killed mid-write leaves the last published
state readable; a resumed run truncates the torn tail and publishes again. The checkpoint has two
slots written in turn, and the group attribute ``current`` names the complete one, so a kill
during a write leaves the previous checkpoint valid.
"""

from __future__ import annotations

import json
import math
import shutil
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import zarr

FRAME_CHUNK = 64
"""Frames per chunk of the scalar series (a few bytes a frame)."""
PARTICLE_FRAME_CHUNK = 4
"""Frames per chunk of the particle arrays: small, so an appended frame rewrites little and a
viewer decodes little to show one frame."""
UNITS = {
    "time": "s", "position": "m", "velocity": "m/s", "angular_velocity": "1/s",
    "hydrodynamic_force": "N", "diameter": "m", "pressure_gradient": "Pa/m",
    "flow_rate": "m3/s", "kinetic_energy": "m2/s2", "mean_velocity": "m/s", "bed_height": "m",
    "particle_flux": "m3/s", "concentration": "1", "streamwise_velocity": "m/s",
    "fields.u": "m/s", "fields.v": "m/s", "fields.w": "m/s", "fields.p": "Pa",
}


class StoreExists(FileExistsError):
    """The store path exists and neither resume nor overwrite was asked for."""


class ResultStore:
    """Writes one run's results into a zarr v3 group."""

    def __init__(self, root: zarr.Group, path: Path) -> None:
        self.root = root
        self.path = path

    # ---- creation --------------------------------------------------------------------------
    @classmethod
    def create(cls, path: str | Path, attrs: dict[str, Any], n_particles: int,
               series: list[str], overwrite: bool = False) -> ResultStore:
        path = Path(path)
        if path.exists():
            if not overwrite:
                raise StoreExists(f"{path} exists: pass --resume to continue it or "
                                  "--overwrite to replace it")
            shutil.rmtree(path)
        root = zarr.open_group(str(path), mode="w", zarr_format=3)
        root.attrs.update({**attrs, "units": UNITS, "status": "running"})
        store = cls(root, path)
        store._frame_array(root, "time", ())
        store._frame_array(root, "step", (), dtype="i8")
        particles = root.create_group("particles")
        for name in ("position", "velocity", "angular_velocity", "hydrodynamic_force"):
            store._frame_array(particles, name, (n_particles, 3), ("particle", "xyz"),
                               chunk=PARTICLE_FRAME_CHUNK)
        series_group = root.create_group("series")
        for name in series:
            store._frame_array(series_group, name, ())
        root.create_group("stats")
        root.create_group("fields")
        root.create_group("checkpoint")
        store.publish()
        return store

    @classmethod
    def open(cls, path: str | Path) -> ResultStore:
        """The store to continue writing: opened from the arrays' own metadata (the truth on
        disk, which may run ahead of the published state after a kill)."""
        if not Path(path).exists():
            raise FileNotFoundError(f"no store at {path}")
        root = zarr.open_group(str(path), mode="r+", zarr_format=3, use_consolidated=False)
        return cls(root, Path(path))

    def publish(self) -> None:
        """Make everything written so far visible to readers at once: the hierarchy's metadata,
        consolidated into the root ``zarr.json`` (written last, atomically)."""
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="Consolidated metadata is currently not")
            zarr.consolidate_metadata(self.root.store)

    @staticmethod
    def _frame_array(group: zarr.Group, name: str, shape: tuple[int, ...],
                     dims: tuple[str, ...] = (), dtype: str = "f8", leading: str = "frame",
                     chunk: int = FRAME_CHUNK) -> zarr.Array:
        return group.create_array(name, shape=(0, *shape), chunks=(chunk, *shape),
                                  dtype=dtype, dimension_names=[leading, *dims],
                                  fill_value=0)

    def write_static(self, group: str, name: str, data: np.ndarray, dims: list[str]) -> None:
        """Write a whole array; one that exists with the same shape is overwritten in place, so
        a reader never finds it missing."""
        g = self.root[group] if group else self.root
        if name in g and g[name].shape == data.shape and g[name].dtype == data.dtype:
            g[name][...] = data
            return
        if name in g:
            del g[name]
        arr = g.create_array(name, shape=data.shape, dtype=data.dtype, dimension_names=dims,
                             chunks=data.shape if data.ndim else None)
        arr[...] = data
        self.publish()

    # ---- frames -----------------------------------------------------------------------------
    @property
    def n_frames(self) -> int:
        return int(self.root["time"].shape[0])

    def append_frame(self, time: float, step: int, particles: dict[str, np.ndarray],
                     series: dict[str, float]) -> None:
        n = self.n_frames
        for name, value in particles.items():
            _append(self.root["particles"][name], n, value)
        for name, value in series.items():
            _append(self.root["series"][name], n, np.asarray(value))
        _append(self.root["step"], n, np.asarray(step))
        _append(self.root["time"], n, np.asarray(time))
        self.publish()

    def append_fields(self, time: float, fields: dict[str, np.ndarray]) -> None:
        g = self.root["fields"]
        if "time" not in g:
            self._frame_array(g, "time", (), leading="snapshot")
            for name, value in fields.items():
                g.create_array(name, shape=(0, *value.shape), chunks=(1, *value.shape),
                               dtype="f8", dimension_names=["snapshot", "x", "y", "z"],
                               fill_value=0)
        n = int(g["time"].shape[0])
        for name, value in fields.items():
            _append(g[name], n, value)
        _append(g["time"], n, np.asarray(time))
        self.publish()

    def truncate(self, n_frames: int, n_snapshots: int) -> None:
        """Drop frames written after the checkpoint that a resumed run continues from."""
        for arr in _arrays(self.root):
            path = arr.path
            if path.startswith("checkpoint") or arr.ndim == 0:
                continue
            dims = arr.metadata.dimension_names or ()
            if dims and dims[0] == "frame" and arr.shape[0] > n_frames:
                arr.resize((n_frames, *arr.shape[1:]))
            if dims and dims[0] == "snapshot" and arr.shape[0] > n_snapshots:
                arr.resize((n_snapshots, *arr.shape[1:]))
        self.publish()

    @property
    def n_snapshots(self) -> int:
        g = self.root["fields"]
        return int(g["time"].shape[0]) if "time" in g else 0

    # ---- checkpoints ------------------------------------------------------------------------
    def write_checkpoint(self, state: dict[str, np.ndarray], meta: dict[str, Any]) -> None:
        group = self.root["checkpoint"]
        slot = "1" if group.attrs.get("current") == "0" else "0"
        # remove the slot on disk: a kill during an earlier delete can leave its arrays behind
        # without the group's metadata, which zarr would then refuse to overwrite
        shutil.rmtree(self.path / "checkpoint" / slot, ignore_errors=True)
        target = group.create_group(slot)
        for name, value in state.items():
            value = np.ascontiguousarray(value)
            arr = target.create_array(name, shape=value.shape, dtype=value.dtype,
                                      chunks=value.shape if value.ndim else None,
                                      dimension_names=[f"{name}_{i}" for i in range(value.ndim)])
            arr[...] = value
        target.attrs["meta"] = json.loads(json.dumps(meta))
        group.attrs["current"] = slot
        self.publish()

    def read_checkpoint(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        group = self.root["checkpoint"]
        slot = group.attrs.get("current")
        if slot is None:
            raise FileNotFoundError("the store holds no checkpoint to resume from")
        target = group[slot]
        state = {name: arr[...] for name, arr in target.arrays()}
        return state, dict(target.attrs["meta"])

    def set_attrs(self, **attrs: Any) -> None:
        self.root.attrs.update(json.loads(json.dumps(attrs, default=_jsonable)))
        self.publish()


def _append(arr: zarr.Array, n: int, value: np.ndarray) -> None:
    if arr.shape[0] < n + 1:
        arr.resize((n + 1, *arr.shape[1:]))
    arr[n] = value


def _arrays(group: zarr.Group):
    for _, arr in group.arrays():
        yield arr
    for _, sub in group.groups():
        yield from _arrays(sub)


def _jsonable(x: Any) -> Any:
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    raise TypeError(f"{type(x)} is not JSON serialisable")
