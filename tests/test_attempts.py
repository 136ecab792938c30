"""The attempt protocol over the server's internal routes, in process (Starlette's test client,
no lifespan, so no scheduler runs): what a Dask worker on another host says instead of opening
the job database. The hosts themselves are ``test_dask_hosts.py``."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError

from pipebed.engine import Progress
from pipebed.engine.run import STEPPING
from pipebed.server.app import create_app
from pipebed.server.config import Settings
from pipebed.server.db.jobstore import JobStore
from pipebed.server.db.records import JobStatus
from pipebed.server.runner.attempts import Channel, attempt_secret
from pipebed.server.runner.worker import Monitor, WorkerTask

HOST = "http://127.0.0.1"
PROGRESS = {"step": 3, "n_steps": 10, "t": 0.1, "t_star": 0.2, "wall_s": 1.0, "eta_s": 2.0,
            "fraction": 0.3, "message": "running"}


def app_and_job(tmp_path: Path, **settings: Any) -> tuple[TestClient, JobStore, str]:
    app = create_app(Settings(data_dir=tmp_path / "data", **settings))
    store: JobStore = app.state.store
    job = store.create("remote", '{"name": "remote"}', 1000, 10)
    assert job is not None and store.claim_next() is not None
    return TestClient(app, base_url=HOST), store, job.id


def call(http: TestClient, job_id: str, attempt: int, operation: str, body: dict[str, Any],
         secret: str) -> Any:
    return http.post(f"/internal/attempts/{job_id}/{attempt}/{operation}", json=body,
                     headers={"Authorization": f"Bearer {secret}"})


def test_an_attempt_speaks_only_with_its_own_secret(tmp_path: Path):
    http, store, job_id = app_and_job(tmp_path, token="server-token")
    key = http.app.state.attempt_key  # type: ignore[attr-defined]
    secret = attempt_secret(key, job_id, 1)
    altered = secret[:-1] + ("1" if secret.endswith("0") else "0")
    for wrong in ("", "server-token", attempt_secret(key, job_id, 2), altered):
        assert call(http, job_id, 1, "start", {"pid": 1}, wrong).status_code == 401
    assert store.get(job_id).worker_pid is None
    started = call(http, job_id, 1, "start", {"pid": 9}, secret).json()
    assert started == {"ours": True, "scene": '{"name": "remote"}'}
    assert call(http, job_id, 1, "start", {"pid": 10}, secret).json()["ours"] is False
    beat = call(http, job_id, 1, "heartbeat", {"progress": PROGRESS}, secret).json()
    assert beat == {"ours": True, "cancelled": False}
    job = store.get(job_id)
    assert (job.step, job.fraction, job.worker_pid) == (3, 0.3, 9)
    assert call(http, job_id, 1, "succeed", {"summary": {"steps": 10}}, secret).json()["ours"]
    assert store.get(job_id).status == JobStatus.successful
    assert call(http, job_id, 1, "nonsense", {}, secret).status_code == 404
    # The key survives a restart of the server (a new app on the same data directory).
    again = create_app(Settings(data_dir=tmp_path / "data"))
    assert again.state.attempt_key == key


def test_an_older_attempt_is_told_to_stop_and_a_cancelled_one_to_leave(tmp_path: Path):
    http, store, job_id = app_and_job(tmp_path)
    key = http.app.state.attempt_key  # type: ignore[attr-defined]
    first, second = attempt_secret(key, job_id, 1), attempt_secret(key, job_id, 2)
    assert call(http, job_id, 1, "start", {"pid": 1}, first).json()["ours"]
    assert store.requeue(job_id, 1, crashed=True) and store.claim_next() is not None
    stale = call(http, job_id, 1, "heartbeat", {"progress": None}, first).json()
    assert stale == {"ours": False, "cancelled": False}
    assert call(http, job_id, 1, "fail", {"message": "late"}, first).json()["ours"] is False
    assert call(http, job_id, 2, "start", {"pid": 2}, second).json()["ours"]
    store.dismiss(job_id)
    gone = call(http, job_id, 2, "heartbeat", {"progress": None}, second).json()
    assert gone == {"ours": False, "cancelled": True}


def test_results_are_served_from_the_configured_directory(tmp_path: Path):
    results = tmp_path / "shared" / "results"
    http, store, job_id = app_and_job(tmp_path, results=f"file://{results}")
    (results / job_id / "store.zarr").mkdir(parents=True)
    (results / job_id / "store.zarr" / "zarr.json").write_text('{"zarr_format": 3}')
    got = http.get(f"/jobs/{job_id}/store/zarr.json")
    assert got.status_code == 200 and got.json() == {"zarr_format": 3}


def test_results_are_a_path_or_a_known_fsspec_url():
    assert Settings(data_dir=Path("d")).results_dir == Path("d") / "jobs"
    assert Settings(results="/mnt/nfs/pipebed").results_dir == Path("/mnt/nfs/pipebed")
    assert str(Settings(results="memory://bucket/pipebed").results_dir) == "memory://bucket/pipebed"
    with pytest.raises(ValidationError, match="nosuchfs"):
        Settings(results="nosuchfs://bucket/pipebed")


def test_the_workers_url_is_an_allowed_host():
    settings = Settings(host="0.0.0.0", port=8000, worker_url="http://head-node:8000/")
    assert settings.internal_url == "http://head-node:8000"
    assert "head-node" in settings.hosts
    assert Settings(host="10.77.0.1", port=9).internal_url == "http://10.77.0.1:9"


class SilentChannel(Channel):
    """A channel that accepts every heartbeat (the monitor's other side, without a server)."""

    def call(self, operation: str, body: dict[str, Any]) -> dict[str, Any]:
        return {"ours": True, "cancelled": False}


def test_progress_reports_race_no_heartbeat(tmp_path: Path):
    """The engine reports progress while the monitor thread takes the latest report to send:
    the report must appear whole (before: the monitor could take it between its two
    statements, and the next line raised TypeError, failing the job; seen under load in
    ``test_dask_hosts.py``)."""
    task = WorkerTask(job_id="j", attempt=1, job_dir=str(tmp_path), threads=1)
    monitor = Monitor(SilentChannel("j", 1), task, threading.Event())
    progress = Progress(step=1, n_steps=10, t=0.0, t_star=0.0, wall_s=1.0, eta_s=None,
                        fraction=0.1, phase=STEPPING)
    done = threading.Event()
    errors: list[BaseException] = []

    def engine() -> None:
        try:
            for _ in range(200_000):
                monitor.report(progress)
        except BaseException as exc:  # noqa: BLE001 - the failure under test
            errors.append(exc)
        finally:
            done.set()

    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)
    try:
        thread = threading.Thread(target=engine)
        thread.start()
        while not done.is_set():
            monitor.beat()
        thread.join()
    finally:
        sys.setswitchinterval(interval)
    assert errors == []


CANCELLED_WORKER = """
import os, sys, threading, time
from pipebed.server.runner.attempts import Channel
from pipebed.server.runner.worker import Monitor, WorkerTask

class Cancelled(Channel):
    def call(self, operation, body):
        print(time.monotonic(), flush=True)  # the moment the worker hears of the cancel
        return {"ours": False, "cancelled": True}

task = WorkerTask(job_id="j", attempt=1, job_dir=sys.argv[1], threads=1,
                  parent_pid=os.getppid(), beat_s=0.2)
Monitor(Cancelled("j", 1), task, threading.Event()).start()
time.sleep(30)  # a step that takes minutes
"""


def test_a_cancelled_worker_process_leaves_right_after_the_beat_that_says_so(tmp_path: Path):
    """A worker process in a long step hears of its job's cancellation at a heartbeat and exits
    then (before: 0.5 s of grace and up to 0.1 s more, so a DELETE took up to 1.1 s to stop
    it on an idle machine and 1.53 s in CI under load)."""
    worker = subprocess.Popen([sys.executable, "-c", CANCELLED_WORKER, str(tmp_path)],
                              stdout=subprocess.PIPE, text=True)
    heard = float(worker.stdout.readline())  # type: ignore[union-attr]
    assert worker.wait(10) == 3
    assert time.monotonic() - heard < 0.3
