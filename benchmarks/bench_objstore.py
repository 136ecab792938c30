"""A run into object storage against the same run on local disk (docs/scale-out.md).

One scene (the 10^3-cell periodic box with two spheres of the server tests, a frame every
1e-3 s, a field snapshot every 5e-3 s) runs into a local store and into ``s3://`` on a moto S3
server on 127.0.0.1 (s3fs through fsspec's configuration), ``--repeat`` times each after one
warm-up run (the Numba cache loaded). It prints the wall time of each, the store's objects and
bytes, and whether the two stores hold the same arrays bit for bit. Nothing leaves the loopback
interface; the S3 figure is therefore the cost of the S3 protocol (HTTP requests, one a chunk and
one a metadata object) without a network's latency:

    PYTHONPATH=$PWD .venv/bin/python benchmarks/bench_objstore.py [--steps 200] [--repeat 3]

With ``--requests`` it counts instead the requests that the moto server logs while five frames
are appended to the finished store of a 40-step run, and while it is published once more.
"""

from __future__ import annotations

import argparse
import collections
import logging
import os
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import fsspec
import numpy as np
import zarr

from pipebed import storage
from pipebed.engine import Scene, run
from pipebed.engine.reference import two_grains
from pipebed.engine.store import ResultStore

COORDINATES = ("frame", "time", "t_star", "step")


def scene(steps: int) -> Scene:
    return Scene.model_validate(two_grains("bench-objstore", run={
        "steps": steps, "output_interval": 1e-3, "field_interval": 5e-3}))


def arrays(source: Any) -> dict[str, np.ndarray]:
    root = zarr.open_group(source, mode="r")
    out = {path: arr[...] for path, arr in root.arrays()}
    for name, group in root.groups():
        out |= {f"{name}/{path}": arr[...] for path, arr in group.arrays()}
    return out


def timed(sc: Scene, out: str | Path) -> float:
    start = time.perf_counter()
    run(sc, out, overwrite=True)
    return time.perf_counter() - start


class RequestCount(logging.Handler):
    """Counts the requests in the moto server's log (werkzeug's), by kind."""

    def __init__(self) -> None:
        super().__init__()
        self.counts: collections.Counter[str] = collections.Counter()

    def emit(self, record: logging.LogRecord) -> None:
        message = record.getMessage()
        for method in ("GET", "PUT", "HEAD", "DELETE", "POST"):
            if f'"{method} ' in message:
                listing = method == "GET" and "list-type" in message
                self.counts["LIST" if listing else method] += 1


def count_requests(url: str, log: RequestCount, n: int = 5) -> None:
    run(scene(40), url, overwrite=True)
    store = ResultStore.open(url)
    series = [name for name, _ in store.root["series"].arrays() if name not in COORDINATES]
    particles = {name: np.zeros((2, 3)) for name in
                 ("position", "velocity", "angular_velocity", "hydrodynamic_force")}
    log.counts.clear()
    start = time.perf_counter()
    for i in range(n):
        store.append_frame(1.0 + i, 0.0, 100 + i, particles, dict.fromkeys(series, 0.0))
    per_frame = (time.perf_counter() - start) / n
    print(f"a frame appended and published: {sum(log.counts.values()) / n:.1f} requests "
          f"({', '.join(f'{k} {v / n:.1f}' for k, v in sorted(log.counts.items()))}), "
          f"{per_frame:.2f} s")
    log.counts.clear()
    start = time.perf_counter()
    store.publish()
    print(f"publish alone: {sum(log.counts.values())} requests "
          f"({', '.join(f'{k} {v}' for k, v in sorted(log.counts.items()))}), "
          f"{time.perf_counter() - start:.2f} s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--requests", action="store_true",
                        help="count the requests of a frame instead of timing runs")
    args = parser.parse_args()
    from moto.server import ThreadedMotoServer

    log = RequestCount()
    werkzeug = logging.getLogger("werkzeug")
    werkzeug.setLevel(logging.INFO if args.requests else logging.ERROR)
    werkzeug.addHandler(log)
    werkzeug.propagate = False
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=args.requests)
    server.start()
    host, port = server.get_host_and_port()
    os.environ.setdefault("AWS_DEFAULT_REGION", "us-east-1")
    fsspec.config.conf["s3"] = {"endpoint_url": f"http://{host}:{port}",
                                "key": "bench", "secret": "bench"}
    fsspec.filesystem("s3").mkdir("bench-results")
    sc = scene(args.steps)
    url = "s3://bench-results/run.zarr"
    if args.requests:
        count_requests(url, log)
        server.stop()
        return
    with tempfile.TemporaryDirectory() as tmp:
        local = Path(tmp) / "run.zarr"
        timed(sc, local)  # warm-up: the kernels loaded from the cache
        local_s = [timed(sc, local) for _ in range(args.repeat)]
        s3_s = [timed(sc, url) for _ in range(args.repeat)]
        same = arrays(str(local)).keys() == arrays(storage.zarr_store(url)).keys() and all(
            np.array_equal(a, b, equal_nan=a.dtype.kind == "f")
            for a, b in zip(arrays(str(local)).values(), arrays(storage.zarr_store(url)).values(),
                            strict=True))
        files = [p for p in local.rglob("*") if p.is_file()]
        place = storage.location(url)
        assert isinstance(place, storage.Location)
        objects = place.fs.find(place.path, detail=True)
        frames = zarr.open_group(str(local), mode="r")["time"].shape[0]
        print(f"scene: 10^3 cells, 2 spheres, {args.steps} steps, {frames} frames")
        print(f"| store | wall s (median of {args.repeat}) | runs | files/objects | bytes |")
        print("| --- | --- | --- | --- | --- |")
        print(f"| local disk | {statistics.median(local_s):.2f} | "
              f"{', '.join(f'{s:.2f}' for s in local_s)} | {len(files)} | "
              f"{sum(p.stat().st_size for p in files)} |")
        print(f"| s3 (moto, 127.0.0.1) | {statistics.median(s3_s):.2f} | "
              f"{', '.join(f'{s:.2f}' for s in s3_s)} | {len(objects)} | "
              f"{sum(o['size'] for o in objects.values())} |")
        print(f"bit-identical arrays: {same}")
    server.stop()


if __name__ == "__main__":
    main()
