"""The result store: zarr v3, readable with ``xarray.open_zarr`` while it grows, CF-described.

Layout (``shared/interface.md`` section 2, docs/conventions.md): root ``time``, ``t_star``,
``step``; groups ``particles``, ``series``, ``stats`` and ``fields``. Every group with frames
holds the coordinates of ``frame`` itself (``frame``, its index, is the simulated time, and
``time``, ``t_star``, ``step``), so ``xr.open_zarr(store, group="series")`` alone plots against
time; every variable and coordinate carries CF ``units`` and ``long_name`` (engine/series.py).
Root attributes are netCDF-safe: a value that is not a string or a number (the scene, the
domain, lists) is stored as JSON text and named in the root attribute ``json_attributes``;
:func:`read_attrs` decodes them, and every reader in the tree goes through it.

The layout is written by xarray (``Dataset.to_zarr``: coordinates, encodings, attributes); the
frames are appended with zarr's ``Array.append``, because xarray's ``to_zarr(append_dim=...)``
rewrites each group's ``zarr.json`` on every append, the root's included, which drops the
consolidated metadata readers rely on (and is several times slower: benchmarks/bench_store.py,
docs/conventions.md).

Never half-written: every write puts the data and the arrays' own metadata first, then publishes
the whole hierarchy's metadata at once as zarr's consolidated metadata in the root
``zarr.json`` (one file, replaced atomically by zarr's local store). A reader that opens the
store with its consolidated metadata (xarray's default) therefore sees one frame count in every
array, whatever the writer is doing, and a writer killed mid-write leaves the last published
state readable; a resumed run truncates the torn tail and publishes again.

The restart checkpoint is not part of the zarr hierarchy (``xr.open_datatree`` does not show it):
one ``checkpoint/state.npz`` file (the state arrays and their metadata as JSON), written to a
temporary name and renamed over the previous one, so a kill during a write leaves the previous
checkpoint whole. A store at an fsspec URL (object storage) keeps the same rules with whole-object
writes instead of renames: ``pipebed/storage.py``.
"""

from __future__ import annotations

import contextlib
import json
import math
import warnings
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr
import zarr

from pipebed import storage

from .grid import Grid
from .series import COORDINATES, FRAME, PARTICLE_ARRAYS, VARIABLES, Meta

FRAME_CHUNK = 4096
"""Frames per chunk of the arrays of one value a frame (the coordinates of the frames and the
series): a reader opening a group loads its index coordinate ``frame`` whole, over HTTP one
request a chunk, so the chunks are few and large (32 kB)."""
PARTICLE_FRAME_CHUNK = 4
"""Frames per chunk of the particle arrays: small, so an appended frame rewrites little and a
viewer decodes little to show one frame."""
CHECKPOINT = Path("checkpoint") / "state.npz"
"""The restart checkpoint inside the store folder (not a zarr node)."""
JSON_ATTRIBUTES = "json_attributes"
"""The root attribute naming the attributes stored as JSON text (space-separated)."""
CONVENTIONS = "CF-1.10"
FRAME_DIMS = ("frame", "snapshot")
"""The dimensions that grow: particle frames, and fluid snapshots."""


class StoreExists(FileExistsError):
    """The store path exists and neither resume nor overwrite was asked for."""


def encode_attrs(attrs: Mapping[str, Any]) -> dict[str, Any]:
    """netCDF-safe attributes: strings and numbers as they are, anything else (dicts, lists,
    booleans, None) as JSON text, named in ``json_attributes``."""
    out: dict[str, Any] = {}
    encoded = []
    for key, value in attrs.items():
        if isinstance(value, str) or (isinstance(value, int | float)
                                      and not isinstance(value, bool)):
            out[key] = value
        else:
            out[key] = json.dumps(value, default=_jsonable)
            encoded.append(key)
    if encoded:
        out[JSON_ATTRIBUTES] = " ".join(encoded)
    return out


def read_attrs(group: zarr.Group | xr.Dataset | Mapping[str, Any]) -> dict[str, Any]:
    """The attributes of a store's group (a zarr group, an xarray dataset or their attribute
    mapping), with the JSON-encoded ones (``json_attributes``) decoded; a store written before
    the encoding reads as it is."""
    attrs = dict(group.attrs if isinstance(group, zarr.Group | xr.Dataset) else group)
    for key in str(attrs.pop(JSON_ATTRIBUTES, "")).split():
        if isinstance(attrs.get(key), str):
            attrs[key] = json.loads(attrs[key])
    return attrs


def has_checkpoint(path: str | Path | storage.Location) -> bool:
    """Whether the store at ``path`` holds a complete checkpoint to resume from."""
    return (storage.location(path) / CHECKPOINT).is_file()


def _coords(dim: str, n: int = 0) -> dict[str, tuple[str, np.ndarray, dict[str, str]]]:
    """The coordinates of a growing dimension, empty: its index (the time) and time, t*, step."""
    return {dim: (dim, np.zeros(n), FRAME.attrs()),
            "time": (dim, np.zeros(n), COORDINATES["time"].attrs()),
            "t_star": (dim, np.zeros(n), COORDINATES["t_star"].attrs()),
            "step": (dim, np.zeros(n, dtype="i8"), COORDINATES["step"].attrs())}


def _attrs(path: str) -> dict[str, str]:
    return VARIABLES[path].attrs()


class ResultStore:
    """Writes one run's results into a zarr v3 store."""

    def __init__(self, root: zarr.Group, path: storage.Place) -> None:
        self.root = root
        self.path = path
        self._opened: dict[str, zarr.Array] = {}
        """The growing arrays by path, opened once: an appended array keeps its shape."""

    def _array(self, path: str) -> zarr.Array:
        if path not in self._opened:
            self._opened[path] = self.root[path]
        return self._opened[path]

    def _append(self, group: str, name: str, value: Any) -> None:
        arr = self._array(f"{group}/{name}" if group else name)
        arr.append(np.asarray(value, dtype=arr.dtype)[None])

    def _append_coords(self, group: str, dim: str, time: float, t_star: float,
                       step: int) -> None:
        for name, value in (("step", step), ("t_star", t_star), ("time", time), (dim, time)):
            self._append(group, name, value)

    # ---- creation --------------------------------------------------------------------------
    @classmethod
    def create(cls, path: str | Path | storage.Location, attrs: dict[str, Any], grid: Grid,
               series: dict[str, tuple[Meta, str]], species: list[str],
               particles: dict[str, np.ndarray], fields: bool,
               overwrite: bool = False) -> ResultStore:
        """A new store: root attributes, the (empty) frame arrays of ``series`` (name: its
        metadata and species), the particles' ``diameter`` and ``species``, and, with
        ``fields``, the (empty) fluid snapshots on ``grid``. It is made in a folder beside
        ``path`` and put in place once published (``storage.commit``), so no reader meets it
        half-made."""
        path = storage.location(path)
        if path.exists() and not overwrite:
            raise StoreExists(f"{path} exists: pass --resume to continue it or "
                              "--overwrite to replace it")
        final, path = path, storage.staging(path)
        n_p = len(particles["diameter"])
        units = _units({name: meta for name, (meta, _) in series.items()})
        root = xr.Dataset(coords=_coords("frame"), attrs=encode_attrs(
            {**attrs, "Conventions": CONVENTIONS, "units": units, "status": "running"}))
        _to_zarr(root, path, None, mode="w")
        vectors = {name: (("frame", "particle", "xyz"), np.zeros((0, n_p, 3)),
                          _attrs(f"particles/{name}"))
                   for name in PARTICLE_ARRAYS}
        flags = {"flag_values": np.arange(len(species), dtype=np.int32),
                 "flag_meanings": " ".join(species)}
        _to_zarr(xr.Dataset(
            {**vectors,
             "diameter": ("particle", particles["diameter"], _attrs("particles/diameter")),
             "species": ("particle", particles["species"].astype(np.int32),
                         {**_attrs("particles/species"), **flags})},
            coords={**_coords("frame"),
                    "xyz": ("xyz", _strings(["x", "y", "z"]), COORDINATES["xyz"].attrs())}),
            path, "particles", chunk=PARTICLE_FRAME_CHUNK)
        columns = {}
        for name, (meta, sp) in series.items():
            columns[name] = ("frame", np.zeros(0), meta.attrs(sp))
        _to_zarr(xr.Dataset(columns, coords=_coords("frame")), path, "series")
        _to_zarr(xr.Dataset(coords={
            "species": ("species", _strings(species), COORDINATES["species"].attrs()),
            **_centres(grid, "yz")}), path, "stats")
        if fields:
            shape = (0, *grid.shape)
            dims = ("snapshot", "x", "y", "z")
            _to_zarr(xr.Dataset({c: (dims, np.zeros(shape), _attrs(f"fields/{c}"))
                                 for c in "uvwp"},
                                coords={**_coords("snapshot"), **_centres(grid, "xyz"),
                                        **_faces(grid)}), path, "fields", chunk=1)
        else:
            _to_zarr(xr.Dataset(), path, "fields")
        with _quiet():
            zarr.consolidate_metadata(str(path))
        storage.commit(path, final)
        return cls(zarr.open_group(storage.zarr_store(final), mode="r+", zarr_format=3,
                                   use_consolidated=False), final)

    @classmethod
    def open(cls, path: str | Path | storage.Location) -> ResultStore:
        """The store to continue writing: opened from the arrays' own metadata (the truth on
        disk, which may run ahead of the published state after a kill)."""
        path = storage.location(path)
        if not path.exists():
            raise FileNotFoundError(f"no store at {path}")
        root = zarr.open_group(storage.zarr_store(path), mode="r+", zarr_format=3,
                               use_consolidated=False)
        return cls(root, path)

    def publish(self) -> None:
        """Make everything written so far visible to readers at once: the hierarchy's metadata,
        consolidated into the root ``zarr.json`` (written last, atomically)."""
        with _quiet():
            zarr.consolidate_metadata(self.root.store)

    # ---- frames -----------------------------------------------------------------------------
    @property
    def n_frames(self) -> int:
        return int(self._array("time").shape[0])

    def append(self, group: str, dim: str, time: float, t_star: float, step: int,
               values: Mapping[str, Any]) -> None:
        """One entry along ``dim`` of ``group`` ('' the root): its ``values``, then the
        coordinates of the entry; not published (the writers publish once per step)."""
        for name, value in values.items():
            self._append(group, name, value)
        self._append_coords(group, dim, time, t_star, step)

    def append_frame(self, time: float, t_star: float, step: int,
                     particles: dict[str, np.ndarray], series: dict[str, float]) -> None:
        """One frame: the particles' arrays and the series, then the coordinates of the frame
        in each group (the root's last), then publish."""
        self.append("particles", "frame", time, t_star, step, particles)
        self.append("series", "frame", time, t_star, step, series)
        self.append("", "frame", time, t_star, step, {})
        self.publish()

    def append_fields(self, time: float, t_star: float, step: int,
                      fields: dict[str, np.ndarray]) -> None:
        self.append("fields", "snapshot", time, t_star, step, fields)
        self.publish()

    def write_stats(self, maps: dict[str, np.ndarray], window: dict[str, Any],
                    publish: bool = True) -> None:
        """The time-averaged cross-section maps (species, y, z), each with its averaging
        window as attributes: created by xarray, then written over in place (xarray's append
        mode keeps an existing variable's attributes)."""
        g = self.root["stats"]
        if all(name in g for name in maps):
            for name, value in maps.items():
                g[name][...] = value
                g[name].attrs.update(window)
        else:
            _to_zarr(xr.Dataset({name: (("species", "y", "z"), value,
                                        {**_attrs(f"stats/{name}"), **window})
                                 for name, value in maps.items()}), self.path, "stats")
        if publish:
            self.publish()

    def truncate(self, n_frames: int, n_snapshots: int) -> None:
        """Drop frames written after the checkpoint that a resumed run continues from."""
        keep = {"frame": n_frames, "snapshot": n_snapshots}
        self._opened.clear()
        with _quiet():
            for arr in _arrays(self.root):
                dims = arr.metadata.dimension_names or ()
                if dims and dims[0] in keep and arr.shape[0] > keep[dims[0]]:
                    arr.resize((keep[dims[0]], *arr.shape[1:]))
        self.publish()

    @property
    def n_snapshots(self) -> int:
        g = self.root["fields"]
        return int(self._array("fields/snapshot").shape[0]) if "snapshot" in g else 0

    # ---- checkpoints ------------------------------------------------------------------------
    def write_checkpoint(self, state: dict[str, np.ndarray], meta: dict[str, Any]) -> None:
        """The state arrays and ``meta`` in one file, put whole over the previous checkpoint."""
        arrays = {name: np.ascontiguousarray(value) for name, value in state.items()}
        storage.write_whole(self.path / CHECKPOINT, lambda f: np.savez(
            f, __meta__=np.array(json.dumps(meta, default=_jsonable)), **arrays))

    def read_checkpoint(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        if not has_checkpoint(self.path):
            raise FileNotFoundError("the store holds no checkpoint to resume from")
        with (self.path / CHECKPOINT).open("rb") as f, np.load(f, allow_pickle=False) as data:
            state = {name: data[name] for name in data.files}
        return state, json.loads(str(state.pop("__meta__")))

    def set_attrs(self, **attrs: Any) -> None:
        """Update root attributes. The root is opened with its consolidated metadata, so the
        rewritten ``zarr.json`` keeps it, and readers never meet a root without it."""
        root = zarr.open_group(storage.zarr_store(self.path), mode="r+", zarr_format=3,
                               use_consolidated=True)
        current = str(root.attrs.get(JSON_ATTRIBUTES, "")).split()
        update = encode_attrs(attrs)
        encoded = str(update.pop(JSON_ATTRIBUTES, "")).split()
        names = [k for k in current if k not in attrs] + encoded
        root.attrs.update({**update, JSON_ATTRIBUTES: " ".join(names)})
        self.publish()


def _units(series: dict[str, Meta]) -> dict[str, str]:
    """The root ``units`` attribute (the contract's): the units of each variable by its name,
    as each variable's own ``units`` says."""
    return {**{name: meta.units for name, meta in COORDINATES.items()},
            **{path.split("/")[-1]: meta.units for path, meta in VARIABLES.items()},
            **{name: meta.units for name, meta in series.items()}}


def _centres(grid: Grid, axes: str) -> dict[str, tuple[str, np.ndarray, dict[str, str]]]:
    return {a: (a, grid.coordinates(-1, "xyz".index(a))[1:-1], COORDINATES[a].attrs())
            for a in axes}


def _faces(grid: Grid) -> dict[str, tuple[str, np.ndarray, dict[str, str]]]:
    return {f"{a}_face": (a, grid.coordinates(i, i)[1:-1], COORDINATES[f"{a}_face"].attrs())
            for i, a in enumerate("xyz")}


def _to_zarr(ds: xr.Dataset, path: storage.Place, group: str | None, mode: str = "a",
             chunk: int = FRAME_CHUNK) -> None:
    """Write ``ds`` into ``group`` (not yet published); arrays along a growing dimension are
    chunked ``chunk`` frames at a time (``FRAME_CHUNK`` where they hold one value a frame),
    whole along the others."""
    encoding = {name: {"chunks": tuple((chunk if var.ndim > 1 else FRAME_CHUNK)
                                       if d in FRAME_DIMS else max(n, 1)
                                       for d, n in zip(var.dims, var.shape, strict=True))}
                for name, var in ds.variables.items() if set(var.dims) & set(FRAME_DIMS)}
    with _quiet():
        ds.to_zarr(storage.zarr_store(path), group=group, mode=mode, consolidated=False,
                   zarr_format=3, encoding=encoding)


def _strings(values: list[str]) -> np.ndarray:
    """Labels as zarr's variable-length strings (fixed-length ones have no v3 spec yet)."""
    return np.array(values, dtype=object)


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """zarr's warnings about what the store holds on purpose: consolidated metadata (not yet in
    the v3 spec) and the checkpoint folder (not a zarr node)."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Consolidated metadata is currently not")
        warnings.filterwarnings("ignore", message="Object at checkpoint is not recognized")
        yield


def _arrays(group: zarr.Group) -> Iterator[zarr.Array]:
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
