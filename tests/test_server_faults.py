"""Failure paths of a real server: a full data directory, a cancel during a long step, a
second server on the same data directory. Same subprocess servers as ``test_server.py``."""

from __future__ import annotations

import errno
import shutil
import subprocess
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from test_server import ServerProcess, _alive, numba_cache, submit, tiny_scene, wait_for

pytestmark = pytest.mark.timeout(600, func_only=True)
__all__ = ["numba_cache"]  # the shared compile-once fixture of test_server.py


@pytest.fixture()
def small_disk(tmp_path: Path) -> Iterator[Path]:
    """A 32 MB tmpfs mounted for the test (root only; skipped where mounting is refused)."""
    mount = tmp_path / "disk"
    mount.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=32m", "tmpfs", str(mount)],
                          capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip() or done.returncode}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=False)


def fill(disk: Path, leave: int) -> Path:
    """Fill the disk to ``leave`` bytes free with one file. A running job writes to the same
    disk meanwhile, so the disk may be full before the file has its planned size (before: that
    ENOSPC failed the test in the helper)."""
    filler = disk / f"filler-{uuid.uuid4().hex}"
    free = shutil.disk_usage(disk).free - leave
    with filler.open("wb", buffering=0) as f:
        while free > 0:
            try:
                free -= f.write(b"\1" * min(free, 1 << 20))
            except OSError as exc:
                if exc.errno != errno.ENOSPC:
                    raise
                break
    return filler


def test_full_disk_fails_the_job_and_refuses_new_ones(small_disk: Path, tmp_path: Path):
    """The disk fills during a run: the job ends ``failed`` saying so (before: the worker died
    first and the job stayed ``running``), a new submission answers 507, and once space is
    freed the server takes jobs again."""
    srv = ServerProcess(small_disk / "data", workers=1,
                        env={"PIPEBED_DISK_RESERVE_BYTES": str(2**20)})
    srv.log = tmp_path / "server.log"  # off the disk that fills
    srv.start()
    try:
        with srv.http() as http:
            job_id = submit(http, tiny_scene(steps=50_000, name="filling"))
            wait_for(http, job_id, lambda i: i["status"] == "running" and i["step"] > 5)
            filler = fill(small_disk, leave=0)
            info = _wait_status(http, job_id, "failed", 120)
            assert "full" in info["message"], info["message"]
            refused = http.post("/jobs", json=tiny_scene(steps=10))
            assert refused.status_code == 507, refused.text
            assert "full" in refused.json()["detail"]
            filler.unlink()
            deadline = time.monotonic() + 30
            while (code := http.post("/jobs", json=tiny_scene(steps=10)).status_code) != 201:
                assert code == 507 and time.monotonic() < deadline, code
                time.sleep(0.5)
    finally:
        srv.stop()


def _wait_status(http: httpx.Client, job_id: str, status: str, timeout: float) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        info = http.get(f"/jobs/{job_id}").json()
        if info["status"] == status:
            return info
        assert info["status"] in ("running", "accepted"), info
        assert time.monotonic() < deadline, f"job still {info['status']}: {info['message']}"
        time.sleep(0.2)


def test_cancel_within_a_second_during_a_long_step(tmp_path: Path):
    """Steps of several seconds (many contact sub-steps): DELETE stops the worker within a
    second (before: only at the next step boundary, 324 s on a heavy job)."""
    srv = ServerProcess(tmp_path / "data", workers=1).start()
    try:
        with srv.http() as http:
            scene = tiny_scene(steps=1000, name="heavy")
            scene["numerics"]["particle_substeps"] = 3_000_000
            job_id = submit(http, scene)
            wait_for(http, job_id, lambda i: i["status"] == "running"
                     and srv.db(job_id)["worker_pid"] is not None)
            time.sleep(3.0)  # into the first step, which takes minutes
            assert http.get(f"/jobs/{job_id}").json()["step"] == 0
            pid = srv.db(job_id)["worker_pid"]
            start = time.monotonic()
            assert http.delete(f"/jobs/{job_id}").json()["status"] == "dismissed"
            while _alive(pid):
                assert time.monotonic() - start < 1.5, "the worker did not stop within a second"
                time.sleep(0.05)
    finally:
        srv.stop()


def test_second_server_on_the_same_data_directory_is_refused(tmp_path: Path):
    first = ServerProcess(tmp_path / "data", workers=1).start()
    try:
        second = ServerProcess(tmp_path / "data", workers=1)
        with pytest.raises(AssertionError, match="another pipebed server"):
            second.start()
        assert first.http().get("/health").status_code == 200
    finally:
        first.stop()
    assert first.proc is not None and first.proc.poll() is not None
