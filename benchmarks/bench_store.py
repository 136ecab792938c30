"""Appending frames: the store's own writer (zarr ``Array.append``) against xarray's
``to_zarr(append_dim="frame")``, on the same layout (docs/conventions.md, "Result store").

Both write one frame of N particles (four (N, 3) arrays) and the eight series into a store made
by ``ResultStore.create``, then publish (consolidate) the metadata. It prints the milliseconds
per frame of each, and whether the root ``zarr.json`` still holds the consolidated metadata in
the middle of an xarray append (the never-torn reads depend on it):

    PYTHONPATH=$PWD .venv/bin/python benchmarks/bench_store.py [--particles 2000] [--frames 100]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import xarray as xr
import zarr

from pipebed.engine.grid import Grid
from pipebed.engine.series import series_meta, series_names
from pipebed.engine.store import ResultStore

SPECIES = ["large", "small"]


def make(path: Path, n: int) -> ResultStore:
    names = series_names(SPECIES, particles=True)
    return ResultStore.create(
        path, {"scene": {"name": "bench"}}, Grid((32, 16, 16), 1e-4),
        {s: series_meta(s, SPECIES) for s in names}, SPECIES,
        {"diameter": np.full(n, 1e-4), "species": np.zeros(n, dtype=np.int32)}, fields=False)


def frame(n: int, f: int) -> tuple[dict[str, np.ndarray], dict[str, float]]:
    rng = np.random.default_rng(f)
    particles = {k: rng.random((n, 3)) for k in
                 ("position", "velocity", "angular_velocity", "hydrodynamic_force")}
    return particles, {s: float(f) for s in series_names(SPECIES, particles=True)}


def own_writer(path: Path, n: int, frames: int) -> float:
    store = make(path, n)
    start = time.perf_counter()
    for f in range(frames):
        particles, values = frame(n, f)
        store.append_frame(f * 1e-3, f * 1e-2, f, particles, values)
    return (time.perf_counter() - start) / frames


def xarray_append(path: Path, n: int, frames: int) -> tuple[float, bool]:
    """xarray's append, group by group, then the same publish; and whether a root
    ``zarr.json`` without the consolidated metadata was seen between the two."""
    make(path, n)
    lost = False
    start = time.perf_counter()
    for f in range(frames):
        particles, values = frame(n, f)
        coords = {"frame": ("frame", [f * 1e-3]), "time": ("frame", [f * 1e-3]),
                  "t_star": ("frame", [f * 1e-2]), "step": ("frame", np.array([f]))}
        groups = {"particles": {k: (("frame", "particle", "xyz"), v[None])
                                for k, v in particles.items()},
                  "series": {k: ("frame", [v]) for k, v in values.items()}, None: {}}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for group, data in groups.items():
                xr.Dataset(data, coords=coords).to_zarr(
                    str(path), group=group, append_dim="frame", consolidated=False,
                    zarr_format=3)
            root = json.loads((path / "zarr.json").read_text())
            lost |= root.get("consolidated_metadata") is None
            zarr.consolidate_metadata(str(path))
    return (time.perf_counter() - start) / frames, lost


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--particles", type=int, default=2000)
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--repeat", type=int, default=3, help="the best of this many, in turn")
    args = parser.parse_args()
    own, other, lost = [], [], False
    for _ in range(args.repeat):
        with tempfile.TemporaryDirectory() as tmp:
            own.append(own_writer(Path(tmp) / "own.zarr", args.particles, args.frames))
            seconds, dropped = xarray_append(Path(tmp) / "xr.zarr", args.particles, args.frames)
            other.append(seconds)
            lost |= dropped
    print(f"{args.particles} particles, {args.frames} frames, best of {args.repeat}")
    print(f"ResultStore.append_frame (zarr Array.append): {min(own) * 1e3:7.1f} ms per frame")
    print(f"xarray to_zarr(append_dim='frame'):          {min(other) * 1e3:7.1f} ms per frame")
    print(f"xarray's append dropped the root's consolidated metadata: {lost}")


if __name__ == "__main__":
    main()
