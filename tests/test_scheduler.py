"""The job store's state machine and the scheduler, in process, with a fake executor.

No worker process runs: the fake executor records launches, and each test says which attempts
end, so claims, fencing, re-queues, stale heartbeats, failures on a full disk and retention are
checked step by step."""

from __future__ import annotations

import sqlite3
import time
from pathlib import Path

import pytest

from pipebed.server.db.jobstore import JobStore
from pipebed.server.db.records import JobStatus
from pipebed.server.files import JobFiles
from pipebed.server.runner.executors import Executor
from pipebed.server.runner.scheduler import Scheduler
from pipebed.server.runner.worker import WorkerTask


class FakeExecutor(Executor):
    name = "fake"

    def __init__(self, slots: int) -> None:
        super().__init__(slots)
        self.running: dict[str, WorkerTask] = {}
        self.ended: list[WorkerTask] = []
        self.launched: list[WorkerTask] = []

    def start(self) -> None:
        pass

    def launch(self, task: WorkerTask) -> None:
        self.running[task.job_id] = task
        self.launched.append(task)

    def end(self, job_id: str) -> None:
        self.ended.append(self.running.pop(job_id))

    def reap(self) -> list[WorkerTask]:
        ended, self.ended = self.ended, []
        return ended

    def active(self) -> list[WorkerTask]:
        return list(self.running.values())

    def close(self, timeout: float) -> None:
        self.running.clear()


@pytest.fixture()
def store(tmp_path: Path) -> JobStore:
    return JobStore(tmp_path / "jobs.sqlite")


def scheduler(store: JobStore, tmp_path: Path, slots: int = 1, **options) -> Scheduler:
    return Scheduler(store, FakeExecutor(slots), tmp_path, threads=1, checkpoint_interval=None,
                     max_restarts=options.pop("max_restarts", 2), poll_s=0.1, shutdown_s=1.0,
                     **options)


def new_job(store: JobStore, name: str = "job") -> str:
    job = store.create(name, "{}", 1000, 10)
    assert job is not None
    return job.id


def test_attempts_fence_every_worker_write(store: JobStore):
    job_id = new_job(store)
    first = store.claim_next()
    assert first is not None and first.attempt == 1 and first.status == JobStatus.running
    assert store.heartbeat(job_id, 1, None)
    assert store.requeue(job_id, 1, crashed=True)
    second = store.claim_next()
    assert second is not None and second.attempt == 2 and second.restarts == 1
    # The first attempt, still running somewhere, can no longer write anything.
    assert not store.heartbeat(job_id, 1, None)
    assert not store.succeed(job_id, 1, {"mean": {}})
    assert not store.fail(job_id, "late", 1)
    assert store.succeed(job_id, 2, {"mean": {}})
    assert store.get(job_id).status == JobStatus.successful
    assert store.claim_next() is None


def test_queue_limit_counts_waiting_jobs_only(store: JobStore):
    a = new_job(store)
    assert store.create("b", "{}", 1, 1, max_queued=2) is not None
    assert store.create("c", "{}", 1, 1, max_queued=2) is None
    store.claim_next()
    assert store.get(a).status == JobStatus.running
    assert store.create("c", "{}", 1, 1, max_queued=2) is not None


def test_scheduler_fills_its_slots_and_resumes_dead_workers(store: JobStore, tmp_path: Path):
    sched = scheduler(store, tmp_path, slots=2, max_restarts=1)
    ids = [new_job(store, f"j{i}") for i in range(3)]
    sched.tick()
    fake: FakeExecutor = sched.executor  # type: ignore[assignment]
    assert [t.job_id for t in fake.launched] == ids[:2]
    fake.end(ids[0])  # died without a final state
    sched.tick()
    assert store.get(ids[0]).restarts == 1
    # Re-queued, it keeps its place in the queue (oldest first) and resumes before ids[2].
    relaunched = fake.launched[2]
    assert relaunched.job_id == ids[0] and relaunched.attempt == 2
    fake.end(ids[0])  # died again: beyond max_restarts
    sched.tick()
    job = store.get(ids[0])
    assert job.status == JobStatus.failed and "died 2 times" in job.message
    assert fake.launched[3].job_id == ids[2]


def test_a_silent_worker_is_resumed_after_the_heartbeat_timeout(store: JobStore, tmp_path: Path):
    sched = scheduler(store, tmp_path, heartbeat_timeout_s=0.2)
    job_id = new_job(store)
    sched.tick()
    assert store.get(job_id).status == JobStatus.running
    fake: FakeExecutor = sched.executor  # type: ignore[assignment]
    fake.running.clear()  # the task vanished without the executor reporting it (a lost host)
    time.sleep(0.3)
    sched.tick()
    job = store.get(job_id)
    assert job.status == JobStatus.running and job.attempt == 2 and job.restarts == 1


def test_an_end_that_cannot_be_recorded_is_retried(store: JobStore, tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch):
    sched = scheduler(store, tmp_path)
    job_id = new_job(store)
    sched.tick()
    fake: FakeExecutor = sched.executor  # type: ignore[assignment]
    fake.end(job_id)
    real = store.requeue
    calls = []

    def full_once(*args, **kwargs):
        calls.append(args)
        if len(calls) == 1:
            raise sqlite3.OperationalError("database or disk is full")
        return real(*args, **kwargs)

    monkeypatch.setattr(store, "requeue", full_once)
    with pytest.raises(sqlite3.OperationalError):
        sched.tick()
    assert store.get(job_id).status == JobStatus.running
    sched.tick()
    assert len(calls) == 2
    assert store.get(job_id).attempt == 2  # re-queued, then claimed again


def test_history_and_retention(store: JobStore, tmp_path: Path):
    sched = scheduler(store, tmp_path, slots=5, max_history=2, retention_s=3600.0)
    ids = [new_job(store, f"j{i}") for i in range(4)]
    sched.tick()
    fake: FakeExecutor = sched.executor  # type: ignore[assignment]
    for job_id in ids:
        JobFiles.at(tmp_path / "jobs", job_id).root.mkdir(parents=True)
        assert store.succeed(job_id, 1, {"mean": {}})
        fake.end(job_id)
        time.sleep(0.01)
    sched.tick()
    kept = {j.id for j in store.list()}
    assert kept == set(ids[2:])
    assert not JobFiles.at(tmp_path / "jobs", ids[0]).root.exists()
    assert JobFiles.at(tmp_path / "jobs", ids[3]).root.exists()
    with sqlite3.connect(store.path) as conn:
        conn.execute("UPDATE jobs SET finished = finished - 7200 WHERE id = ?", (ids[2],))
    sched.tick()
    assert {j.id for j in store.list()} == {ids[3]}


def test_an_attempt_is_started_once(store: JobStore):
    """A second run of one attempt (Dask re-running the task of a vanished worker) is refused,
    so two runs never share an attempt; the scheduler re-queues the job under a new one."""
    job_id = new_job(store)
    store.claim_next()
    assert store.start_attempt(job_id, 1, 100) is not None
    assert store.start_attempt(job_id, 1, 200) is None
    assert store.get(job_id).worker_pid == 100


class RemoteExecutor(FakeExecutor):
    """Attempts that outlive the server and report over HTTP, as Dask's do."""

    name = "remote"
    outlives_server = True
    remote = True

    def __init__(self, slots: int) -> None:
        super().__init__(slots)
        self.adopted: dict[str, WorkerTask] = {}

    def adopt(self, task: WorkerTask) -> None:
        self.adopted[task.job_id] = task

    def active(self) -> list[WorkerTask]:
        return [*self.running.values(), *self.adopted.values()]

    def detached(self) -> list[WorkerTask]:
        return list(self.adopted.values())

    def forget(self, job_id: str) -> None:
        self.adopted.pop(job_id, None)
        self.running.pop(job_id, None)


def remote_scheduler(store: JobStore, tmp_path: Path, **options) -> Scheduler:
    return Scheduler(store, RemoteExecutor(1), tmp_path, attempt_key=b"k" * 32,
                     server_url="http://10.0.0.1:8000", threads=1, checkpoint_interval=None,
                     max_restarts=2, poll_s=0.1, shutdown_s=1.0, **options)


def test_a_restarted_server_takes_over_remote_attempts(store: JobStore, tmp_path: Path):
    """Remote attempts run on through a server restart: the new server adopts their jobs
    (before: re-queued, and the running attempt was thrown away), frees the slot once the job
    finishes, and a stop leaves them running."""
    from pipebed.server.runner.attempts import attempt_secret

    running, waiting = new_job(store, "running"), new_job(store, "waiting")
    store.claim_next()
    assert store.start_attempt(running, 1, 42) is not None
    sched = remote_scheduler(store, tmp_path)
    sched.recover()
    fake: RemoteExecutor = sched.executor  # type: ignore[assignment]
    assert store.get(running).status == JobStatus.running and store.get(running).attempt == 1
    assert set(fake.adopted) == {running}
    task = fake.adopted[running]
    assert task.db_path is None and task.server_url == "http://10.0.0.1:8000"
    assert task.secret == attempt_secret(b"k" * 32, running, 1)
    sched.tick()
    assert fake.launched == []  # the slot is the adopted attempt's
    assert store.succeed(running, 1, {"mean": {}})
    sched.tick()
    assert [t.job_id for t in fake.launched] == [waiting]
    restarted = remote_scheduler(store, tmp_path)
    restarted.start()
    restarted.stop()
    assert store.get(waiting).status == JobStatus.running  # left to run on
    assert set(restarted.executor.adopted) == {waiting}  # type: ignore[attr-defined]


def test_a_queued_remote_attempt_is_not_stale(store: JobStore, tmp_path: Path):
    """An attempt waiting in the executor's queue for a worker does not time out; once the
    executor has lost it (or it started and went silent) the heartbeat timeout applies."""
    sched = remote_scheduler(store, tmp_path, heartbeat_timeout_s=0.2)
    job_id = new_job(store)
    sched.tick()
    time.sleep(0.3)
    sched.tick()
    assert store.get(job_id).attempt == 1
    assert store.start_attempt(job_id, 1, 7) is not None
    time.sleep(0.3)
    sched.tick()
    job = store.get(job_id)
    assert job.attempt == 2 and job.restarts == 1
