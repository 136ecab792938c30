"""A store is never half-written: readers over HTTP during a run, and a writer killed mid-write.

The writer is a real run in a subprocess appending a frame every step; the reader opens the store
the way users do (``xarray.open_zarr`` over HTTP through fsspec, consolidated metadata)."""

from __future__ import annotations

import functools
import http.server
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import xarray as xr
from test_server import SERVER_ENV, tiny_scene

from pipebed import storage

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.timeout(900, func_only=True)
SCENE = tiny_scene(steps=5000, name="appending")
SCENE["run"].update(output_interval=1e-9, checkpoint_interval=0.5)  # a frame every step


def start_writer(where: str) -> subprocess.Popen[bytes]:
    """A run in a subprocess appending a frame every step to the store at ``where`` (a path or
    an fsspec URL)."""
    code = ("from pipebed import engine\n"
            f"engine.run(engine.Scene.model_validate({SCENE!r}), {where!r})\n")
    return subprocess.Popen([sys.executable, "-c", code], cwd=REPO,
                            env={**os.environ, **SERVER_ENV},
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def wait_for_frames(where: str, proc: subprocess.Popen[bytes], n: int) -> None:
    """Until the store at ``where`` shows ``n`` frames in its consolidated metadata."""
    deadline = time.monotonic() + 600
    while True:
        assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else ""
        try:
            if xr.open_zarr(storage.zarr_store(where, read_only=True),
                            consolidated=True).sizes["frame"] >= n:
                return
        except (OSError, KeyError, ValueError):
            pass
        assert time.monotonic() < deadline, "the run wrote no frames"
        time.sleep(0.2)


@pytest.fixture()
def served(tmp_path: Path) -> Iterator[str]:
    """``tmp_path`` over HTTP on a free loopback port (a plain static file server)."""
    handler = functools.partial(_QuietHandler, directory=str(tmp_path))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{server.server_address[1]}"
    server.shutdown()


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args: object) -> None:
        pass


def frame_counts(source: str | Path) -> set[int]:
    """Frame counts of every group with frames: each group opened alone (``open_zarr`` refuses
    conflicting sizes within it), and all of them from one read of the metadata (a tree)."""
    for group in (None, "particles", "series"):
        xr.open_zarr(source, group=group)
    tree = xr.open_datatree(source, engine="zarr", consolidated=True)
    return {tree[group].sizes["frame"] for group in ("/", "particles", "series")}


def test_readers_over_http_never_see_a_torn_frame(tmp_path: Path, served: str):
    store = tmp_path / "run.zarr"
    proc = start_writer(str(store))
    try:
        wait_for_frames(store, proc, 3)
        failures, seen = [], set()
        for _ in range(500):
            try:
                counts = frame_counts(f"{served}/run.zarr")
                if len(counts) != 1:
                    failures.append(counts)
                seen |= counts
            except Exception as exc:  # noqa: BLE001 - every failure counts
                failures.append(repr(exc))
        assert proc.poll() is None, "the run ended before the reads did"
    finally:
        proc.kill()
        proc.wait()
    assert not failures, f"{len(failures)} of 500 reads failed: {failures[:3]}"
    assert len(seen) > 10, "the store did not grow while it was read"


def test_a_writer_killed_mid_write_leaves_a_store_that_opens(tmp_path: Path):
    """SIGKILL at three moments of a run that writes a frame every step (so almost always
    inside a write): the store opens, with one frame count in every group."""
    for kill_after in (0.05, 0.3, 0.7):
        store = tmp_path / f"killed-{kill_after}.zarr"
        proc = start_writer(str(store))
        wait_for_frames(store, proc, 3)
        time.sleep(kill_after)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        counts = frame_counts(store)
        assert len(counts) == 1, (kill_after, counts)
