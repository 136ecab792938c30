"""Results in object storage (issue 18, item 2): stores at fsspec URLs, never torn.

The S3 tests talk to a real S3 API: moto's server on a free 127.0.0.1 port, s3fs pointed at it
through fsspec's configuration (``FSSPEC_S3``, as a deployment sets it on every host); they skip
where moto or s3fs is missing. The ``memory://`` tests check the commit order of the storage
module itself. No traffic leaves the loopback interface.
"""

from __future__ import annotations

import json
import logging
import signal
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import fsspec
import numpy as np
import pytest
import xarray as xr
import zarr
from pydantic import ValidationError
from test_server import ServerProcess, submit, tiny_scene, wait_for
from test_store_consistency import frame_counts, start_writer, wait_for_frames

from pipebed import storage
from pipebed.engine import Cancelled, Scene, run
from pipebed.engine.store import has_checkpoint, read_attrs
from pipebed.server.config import Settings
from pipebed.server.files import JobFiles
from pipebed.viewer.reader import StoreReader

pytestmark = pytest.mark.timeout(900, func_only=True)
BUCKET = "pipebed-results"
SCENE = tiny_scene(steps=40, name="objstore")
SCENE["run"].update(output_interval=1e-3, field_interval=4e-3)  # 11 frames, 3 snapshots


@pytest.fixture(scope="module")
def s3() -> Iterator[dict[str, str]]:
    """A moto S3 server on 127.0.0.1 with one bucket; fsspec configured to reach it, in this
    process and (through the environment) in every process it starts."""
    pytest.importorskip("s3fs", reason="s3fs is not installed (the test extra has it)")
    moto_server = pytest.importorskip("moto.server",
                                      reason="moto[server] is not installed (the test extra)")
    logging.getLogger("werkzeug").setLevel(logging.ERROR)
    server = moto_server.ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    options = {"endpoint_url": f"http://{host}:{port}", "key": "test", "secret": "test"}
    env = {"FSSPEC_S3": json.dumps(options), "AWS_DEFAULT_REGION": "us-east-1",
           "AWS_EC2_METADATA_DISABLED": "true"}
    with pytest.MonkeyPatch.context() as mp:
        for name, value in env.items():
            mp.setenv(name, value)
        mp.setitem(fsspec.config.conf, "s3", options)
        fsspec.filesystem("s3").mkdir(BUCKET)
        yield env
    server.stop()


def read_all(source: Any) -> dict[str, np.ndarray]:
    """Every array of a store by its path, as stored."""
    root = zarr.open_group(source, mode="r")
    return {path: arr[...] for path, arr in root.arrays()} | {
        f"{name}/{path}": arr[...] for name, group in root.groups()
        for path, arr in group.arrays()}


def assert_same(expected: dict[str, np.ndarray], got: dict[str, np.ndarray]) -> None:
    assert expected.keys() == got.keys()
    for key, value in expected.items():
        assert value.dtype == got[key].dtype, key
        np.testing.assert_array_equal(value, got[key], err_msg=key, strict=True)


def test_a_run_at_an_s3_url_is_bit_identical_to_the_run_on_local_disk(s3, tmp_path: Path):
    scene = Scene.model_validate(SCENE)
    url = f"s3://{BUCKET}/identical.zarr"
    run(scene, tmp_path / "local.zarr")
    run(scene, url)
    assert_same(read_all(str(tmp_path / "local.zarr")), read_all(storage.zarr_store(url)))
    attrs = read_attrs(zarr.open_group(storage.zarr_store(url), mode="r"))
    assert attrs["status"] == "finished" and attrs["summary"]["steps"] == 40
    assert has_checkpoint(url)
    reader = StoreReader(url)  # the viewer, as the server opens it for /jobs/ID/view
    local = read_all(str(tmp_path / "local.zarr"))
    assert reader.n_frames == len(local["time"]) > 2
    np.testing.assert_array_equal(reader.frame(reader.n_frames - 1)[0],  # kept as float32
                                  local["particles/position"][-1].astype(np.float32))
    with pytest.raises(FileExistsError, match="--resume"):
        run(scene, url)
    run(scene, url, overwrite=True)  # replaced whole: the same store again
    assert_same(read_all(str(tmp_path / "local.zarr")), read_all(storage.zarr_store(url)))


def test_resume_from_a_checkpoint_on_s3_is_bit_identical(s3, tmp_path: Path):
    scene = Scene.model_validate(SCENE)
    run(scene, tmp_path / "whole.zarr")
    url = f"s3://{BUCKET}/split.zarr"
    calls = {"n": 0}

    def stop_halfway() -> bool:
        calls["n"] += 1
        return calls["n"] > 17

    with pytest.raises(Cancelled):
        run(scene, url, should_stop=stop_halfway)
    assert read_attrs(zarr.open_group(storage.zarr_store(url), mode="r"))["status"] == "cancelled"
    run(scene, url, resume=True)
    assert_same(read_all(str(tmp_path / "whole.zarr")), read_all(storage.zarr_store(url)))


def test_readers_of_an_s3_store_never_see_a_torn_frame(s3):
    """Reads while a writer appends a frame every step: one frame count in every group, each
    time; then SIGKILL (almost always inside a write) leaves a store that opens whole."""
    url = f"s3://{BUCKET}/appending.zarr"
    proc = start_writer(url)
    try:
        wait_for_frames(url, proc, 3)
        failures, seen = [], set()
        for _ in range(100):
            try:
                counts = frame_counts(storage.zarr_store(url, read_only=True))
                if len(counts) != 1:
                    failures.append(counts)
                seen |= counts
            except Exception as exc:  # noqa: BLE001 - every failure counts
                failures.append(repr(exc))
        assert proc.poll() is None, "the run ended before the reads did"
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    finally:
        proc.kill()
        proc.wait()
    assert not failures, f"{len(failures)} of 100 reads failed: {failures[:3]}"
    assert len(seen) > 5, "the store did not grow while it was read"
    assert len(frame_counts(storage.zarr_store(url, read_only=True))) == 1


def test_a_job_on_a_server_with_s3_results_succeeds_and_is_served(s3, tmp_path: Path):
    srv = ServerProcess(tmp_path / "data", workers=1,
                        env={**s3, "PIPEBED_RESULTS": f"s3://{BUCKET}/jobs"}).start()
    try:
        with srv.http() as http:
            job_id = submit(http, SCENE)
            job = wait_for(http, job_id, lambda info: info["status"] == "successful")
            summary = http.get(f"/jobs/{job_id}/results").json()
            assert summary["steps"] == 40 and job["progress"] == 100
            served = xr.open_zarr(f"{srv.url}/jobs/{job_id}/store", group="series")
            url = f"s3://{BUCKET}/jobs/{job_id}/store.zarr"
            direct = xr.open_zarr(storage.zarr_store(url, read_only=True), group="series")
            xr.testing.assert_identical(served.load(), direct.load())
            assert http.get(f"/jobs/{job_id}/store/no/such/key").status_code == 404
            assert http.get(f"/jobs/{job_id}/store/particles/").status_code == 200
            assert not (tmp_path / "data" / "jobs" / job_id).exists()  # nothing written locally
            assert http.delete(f"/jobs/{job_id}").status_code == 200
            folder = storage.location(f"s3://{BUCKET}/jobs/{job_id}")
            deadline = time.monotonic() + 30
            while folder.exists():  # the scheduler purges the dismissed job's objects
                assert time.monotonic() < deadline, "the dismissed job's objects stayed"
                time.sleep(0.2)
    finally:
        srv.stop()


# ---- the storage module itself, on fsspec's in-memory file system -----------------------------
class Recording:
    """Records the order in which objects are put into an in-memory file system (its ``pipe``
    puts each object through ``pipe_file``)."""

    def __init__(self, fs: fsspec.AbstractFileSystem, monkeypatch: pytest.MonkeyPatch) -> None:
        self.keys: list[str] = []
        pipe_file = fs.pipe_file

        def record(path: str, value: bytes, **kwargs: Any) -> Any:
            self.keys.append(path)
            return pipe_file(path, value, **kwargs)

        monkeypatch.setattr(fs, "pipe_file", record)


def test_a_new_store_appears_with_its_root_metadata_last(tmp_path: Path,
                                                        monkeypatch: pytest.MonkeyPatch):
    made = tmp_path / "made"
    (made / "series" / "time" / "c").mkdir(parents=True)
    (made / "zarr.json").write_text('{"zarr_format": 3, "node_type": "group"}')
    (made / "series" / "zarr.json").write_text("{}")
    (made / "series" / "time" / "c" / "0").write_bytes(b"chunk")
    final = storage.location("memory://commit/store.zarr")
    assert isinstance(final, storage.Location)
    final.fs.pipe_file(f"{final.path}/stale/c/0", b"old")  # a store there before
    recording = Recording(final.fs, monkeypatch)
    storage.commit(made, final)
    assert recording.keys[-1] == f"{final.path}/zarr.json"
    assert len(recording.keys) == 3 and not made.exists()
    assert not (final / "stale").exists()
    assert (final / "series/time/c/0").read_bytes() == b"chunk"
    assert storage.read_key(final, "series/time/c/0") == b"chunk"
    assert storage.read_key(final, "series") == ["time", "zarr.json"]
    assert storage.read_key(final, "nothing") is None
    with pytest.raises(PermissionError):
        storage.read_key(final, "series/../../elsewhere")
    storage.remove(final)
    assert not final.exists()


def test_a_checkpoint_is_put_whole_once_written():
    target = storage.location("memory://whole/checkpoint/state.npz")
    target.write_bytes(b"previous")
    seen = []

    def write(f: Any) -> None:
        f.write(b"new ")
        seen.append(target.read_bytes())  # mid-write, readers still get the previous one
        f.write(b"checkpoint")

    storage.write_whole(target, write)
    assert seen == [b"previous"] and target.read_bytes() == b"new checkpoint"


def test_places_are_paths_where_local_and_locations_elsewhere(tmp_path: Path):
    assert storage.location(f"file://{tmp_path}") == tmp_path
    assert storage.location(str(tmp_path)) == tmp_path
    remote = storage.location("memory://bucket/jobs")
    assert isinstance(remote, storage.Location) and str(remote / "a" / "b") == \
        "memory://bucket/jobs/a/b"
    files = JobFiles.at(remote, "job1")
    assert str(files.store) == "memory://bucket/jobs/job1/store.zarr"
    assert files.lock.is_relative_to(Path(tempfile.gettempdir()))
    assert JobFiles.at(tmp_path, "job1").lock == tmp_path / "job1" / "lock"


def test_the_results_setting_takes_any_fsspec_url():
    assert Settings(results="memory://bucket/jobs").results_dir == storage.location(
        "memory://bucket/jobs")
    assert Settings(results="file:///mnt/nfs/pipebed").results_dir == Path("/mnt/nfs/pipebed")
    with pytest.raises(ValidationError, match="nosuchfs"):
        Settings(results="nosuchfs://bucket/jobs")
