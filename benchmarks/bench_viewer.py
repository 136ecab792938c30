"""Server-side update rate of the 3D viewer for 10^3, 10^4 and 10^5 particles.

For each size a synthetic pipe store is written (docs/conventions.md layout, frames chunked by
``engine.store.PARTICLE_FRAME_CHUNK`` as the engine writes them), a
:class:`pipebed.viewer.StoreViewer` is opened on it and one websocket client is connected that
reads and discards everything the viewer sends (so that the messages are really serialised and
sent). Then, per size and for one copy of the particles and for three (the periodic images):

- ``push/s``: 1 / the time :meth:`StoreViewer.push_frame` takes on a frame already in memory
  (bed test, colours, bed surface, batched-mesh position and colour updates queued);
- ``delivered/s``: frames per second when each frame is pushed and then awaited until the
  client has received its position update (push + serialise + compress + send);
- ``MB/frame``: bytes received by the client per frame (zstd-compressed by viser);
- ``show_frame/s``: :meth:`StoreViewer.show_frame` (reading the frame from zarr, then the push),
  back to back without waiting for the client;
- ``cold read ms``: the first read of a frame by a fresh :class:`StoreReader` (it decodes the
  whole chunk of frames and keeps it for the next ones).

Run: ``.venv/bin/python benchmarks/bench_viewer.py [--sizes 1000 10000 100000] [--frames 20]``
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import shutil
import tempfile
import threading
import time
from pathlib import Path

import msgspec
import numpy as np
import viser
import viser._messages
import websockets.sync.client
import zarr
import zstandard

from pipebed.engine.store import PARTICLE_FRAME_CHUNK, encode_attrs
from pipebed.viewer import StoreReader, StoreViewer

D = 5.0e-3
LENGTH = 4 * D
BOX = 1.2 * D
U_B = 0.18
#: The batched mesh whose position updates the client counts (species 0, the frame itself).
WATCHED = "/particles/0/image+0"


def write_store(path: Path, n: int, n_frames: int, seed: int = 0) -> None:
    """A pipe store with ``n`` spheres of one size at 30 % of the pipe volume."""
    rng = np.random.default_rng(seed)
    d = (0.3 * math.pi / 4 * D**2 * LENGTH * 6 / (math.pi * n)) ** (1 / 3)
    r_max = D / 2 - d / 2
    rad = r_max * np.sqrt(rng.uniform(size=n))
    phi = rng.uniform(0, 2 * np.pi, n)
    pos0 = np.column_stack(
        [rng.uniform(0, LENGTH, n), BOX / 2 + rad * np.cos(phi), BOX / 2 + rad * np.sin(phi)]
    )
    vel = np.zeros_like(pos0)
    moving = pos0[:, 2] > BOX / 2 - D / 6
    vel[moving, 0] = 0.8 * U_B
    dt = 0.01
    scene = {
        "name": f"bench_{n}",
        "gravity": [0.0, 0.0, -9.81],
        "fluid": {"density": 1000.0, "kinematic_viscosity": 1.0e-6},
        "domain": {"kind": "pipe", "diameter": D, "length": LENGTH, "box_width": BOX},
        "flow": {"bulk_velocity": U_B},
        "species": [{"name": "grain", "diameter": d, "density": 2500.0}],
    }
    root = zarr.open_group(str(path), mode="w", zarr_format=3)
    root.attrs.update(encode_attrs(
        {
            "scene": scene,
            "species": ["grain"],
            "domain": {
                "kind": "pipe",
                "lengths": [LENGTH, BOX, BOX],
                "diameter": D,
                "centre": [BOX / 2, BOX / 2],
            },
            "status": "finished",
            "units": {},
            "models": [],
        }
    ))
    frames = np.stack([pos0 + vel * f * dt for f in range(n_frames)])
    frames[..., 0] %= LENGTH
    opts = {"chunks": (PARTICLE_FRAME_CHUNK, n, 3), "dimension_names": ("frame", "particle", "xyz")}
    root.create_array("particles/position", data=frames, **opts)
    root.create_array("particles/velocity", data=np.broadcast_to(vel, frames.shape), **opts)
    root.create_array("particles/diameter", data=np.full(n, d), dimension_names=("particle",))
    root.create_array(
        "particles/species", data=np.zeros(n, dtype=np.int32), dimension_names=("particle",)
    )
    root.create_array("time", data=np.arange(n_frames) * dt, dimension_names=("frame",))
    root.create_array("step", data=np.arange(n_frames), dimension_names=("frame",))


class Drain:
    """A websocket client that reads and counts everything the viser server sends."""

    def __init__(self, port: int) -> None:
        self.bytes = 0
        self.frames = 0
        self.ws = websockets.sync.client.connect(
            f"ws://127.0.0.1:{port}",
            subprotocols=[f"viser-v{viser.__version__}"],
            max_size=None,
        )
        # viser counts a client as connected once it has reported its camera.
        camera = viser._messages.ViewerCameraMessage(
            wxyz=(1.0, 0.0, 0.0, 0.0),
            position=(0.0, -3.0, 0.0),
            fov=0.87,
            near=0.01,
            far=100.0,
            image_height=720,
            image_width=1280,
            look_at=(0.0, 0.0, 0.0),
            up_direction=(0.0, 0.0, 1.0),
        )
        self.ws.send(msgspec.msgpack.encode(camera.as_serializable_dict()))
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        zstd = zstandard.ZstdDecompressor()
        try:
            for message in self.ws:
                self.bytes += len(message)
                inner_len = int.from_bytes(message[:8], "little")
                comp_len = int.from_bytes(message[8:16], "little")
                inner = zstd.decompress(message[16 : 16 + comp_len], max_output_size=inner_len)
                for m in msgspec.msgpack.decode(inner)["messages"]:
                    if (
                        m.get("type") == "SceneNodeUpdateMessage"
                        and m.get("name") == WATCHED
                        and "batched_positions" in m.get("updates", {})
                    ):
                        self.frames += 1
        except websockets.exceptions.ConnectionClosed:
            pass

    def wait_quiet(self, seconds: float = 0.3, timeout: float = 60.0) -> None:
        """Wait until nothing has arrived for ``seconds``."""
        end = time.monotonic() + timeout
        last = -1
        while time.monotonic() < end and last != self.bytes:
            last = self.bytes
            time.sleep(seconds)

    def close(self) -> None:
        """Close the connection."""
        self.ws.close()


def bench(n: int, n_frames: int, repeats: int, workdir: Path) -> dict[str, float]:
    """Rates for one size."""
    path = workdir / f"bench_{n}.zarr"
    write_store(path, n, n_frames)
    viewer = StoreViewer(path, poll_interval=3600.0)
    drain = Drain(viewer.port)
    try:
        end = time.monotonic() + 30.0
        while not viewer.server.get_clients():
            if time.monotonic() > end:
                raise RuntimeError("the benchmark client did not register with viser")
            time.sleep(0.05)
        drain.wait_quiet()
        data = [viewer.reader.frame(i) for i in range(n_frames)]
        out: dict[str, float] = {}
        for images in (False, True):
            key = "images" if images else "single"
            viewer.show_images.value = images
            drain.wait_quiet()
            bytes0 = drain.bytes
            push_time = 0.0
            t0 = time.perf_counter()
            for k in range(repeats):
                # Frame 0 is on screen already: start at 1 so that every push changes it.
                pos, vel = data[(k + 1) % n_frames]
                frames0 = drain.frames
                t_push = time.perf_counter()
                viewer.push_frame(pos, vel)
                push_time += time.perf_counter() - t_push
                deadline = time.perf_counter() + 30.0
                while drain.frames == frames0 and time.perf_counter() < deadline:
                    time.sleep(0.001)
            elapsed = time.perf_counter() - t0
            drain.wait_quiet()
            out[f"{key}_push_fps"] = repeats / push_time
            out[f"{key}_delivered_fps"] = repeats / elapsed
            out[f"{key}_mb"] = (drain.bytes - bytes0) / repeats / 1e6
        t0 = time.perf_counter()
        for i in range(n_frames):
            viewer.show_frame(i)
        out["frame_fps"] = n_frames / (time.perf_counter() - t0)
        drain.wait_quiet()
        reader = StoreReader(path)
        t0 = time.perf_counter()
        reader.frame(n_frames // 2)
        out["cold_read_ms"] = 1e3 * (time.perf_counter() - t0)
        return out
    finally:
        drain.close()
        viewer.close()


def main() -> None:
    """Command line entry."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000, 100000])
    parser.add_argument("--frames", type=int, default=10, help="frames in the store")
    parser.add_argument("--repeats", type=int, default=20, help="frames pushed per case")
    args = parser.parse_args()
    workdir = Path(tempfile.mkdtemp(prefix="bench_viewer_"))
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores "
        f"(load {os.getloadavg()[0]:.1f}), Python {platform.python_version()}, "
        f"viser {viser.__version__}, zarr {zarr.__version__}"
    )
    print(
        "| particles | push/s, 1 copy | delivered/s | MB/frame | push/s, 3 copies "
        "| delivered/s | MB/frame | show_frame/s (3 copies, zarr read, not awaited) "
        "| cold read ms |"
    )
    print("| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    try:
        for n in args.sizes:
            r = bench(n, args.frames, args.repeats, workdir)
            print(
                f"| {n} | {r['single_push_fps']:.1f} | {r['single_delivered_fps']:.1f} "
                f"| {r['single_mb']:.3f} | {r['images_push_fps']:.1f} "
                f"| {r['images_delivered_fps']:.1f} | {r['images_mb']:.3f} "
                f"| {r['frame_fps']:.1f} | {r['cold_read_ms']:.0f} |",
                flush=True,
            )
    finally:
        shutil.rmtree(workdir, ignore_errors=True)


if __name__ == "__main__":
    main()
