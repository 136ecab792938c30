"""The scheduler, in process, with fake executors (the job store alone: test_job_store.py).

No worker process runs: the fake executor records launches, and each test says which attempts
end, so claims, capacity, re-queues, stale heartbeats, cancellation, failures on a full disk and
retention are checked step by step. ``ThreadExecutor`` runs each attempt as a thread with a fake
engine under the real worker monitor and database channel, for cancellation and shutdown."""

from __future__ import annotations

import sqlite3
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path

import pytest

from pipebed.server.db.jobstore import JobStore
from pipebed.server.db.records import JobStatus
from pipebed.server.files import JobFiles
from pipebed.server.runner.executors import DaskExecutor, Executor, Unavailable
from pipebed.server.runner.scheduler import Scheduler
from pipebed.server.runner.worker import Monitor, WorkerTask, worker_environment


class FakeExecutor(Executor):
    name = "fake"

    def __init__(self, slots: int, gpus: int = 0) -> None:
        super().__init__(slots, gpus)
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


def scheduler(store: JobStore, tmp_path: Path, slots: int = 1, gpus: int = 0,
              **options) -> Scheduler:
    return Scheduler(store, FakeExecutor(slots, gpus), tmp_path, threads=1,
                     checkpoint_interval=None, max_restarts=options.pop("max_restarts", 2),
                     poll_s=0.1, shutdown_s=1.0,
                     **options)


def new_job(store: JobStore, name: str = "job", device: str = "cpu") -> str:
    job = store.create(name, "{}", 1000, 10, device=device)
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


def test_gpu_jobs_take_one_gpu_each_beside_the_cpu_workers(store: JobStore, tmp_path: Path):
    sched = scheduler(store, tmp_path, slots=1, gpus=2)
    cpu = [new_job(store, f"cpu{i}") for i in range(2)]
    gpu = [new_job(store, f"gpu{i}", device="cuda") for i in range(3)]
    sched.tick()
    fake: FakeExecutor = sched.executor  # type: ignore[assignment]
    running = {t.job_id: t for t in fake.launched}
    assert set(running) == {cpu[0], gpu[0], gpu[1]}
    assert running[cpu[0]].device == "cpu" and running[cpu[0]].gpu is None
    assert {running[gpu[0]].gpu, running[gpu[1]].gpu} == {0, 1}
    assert all(running[j].device == "cuda" for j in gpu[:2])
    freed = running[gpu[0]].gpu
    fake.end(gpu[0])
    store.succeed(gpu[0], 1, {})
    sched.tick()
    # The freed GPU goes to the next GPU job; the waiting CPU job does not take it.
    assert fake.launched[-1].job_id == gpu[2] and fake.launched[-1].gpu == freed
    assert store.get(cpu[1]).status == JobStatus.accepted
    fake.end(cpu[0])
    store.succeed(cpu[0], 1, {})
    sched.tick()
    assert fake.launched[-1].job_id == cpu[1] and fake.launched[-1].gpu is None


def test_without_gpus_a_gpu_job_waits_and_cpu_jobs_pass_it(store: JobStore, tmp_path: Path):
    sched = scheduler(store, tmp_path, slots=2, gpus=0)
    waiting = new_job(store, "gpu", device="cuda")
    later = new_job(store, "cpu")
    sched.tick()
    fake: FakeExecutor = sched.executor  # type: ignore[assignment]
    assert [t.job_id for t in fake.launched] == [later]
    assert store.get(waiting).status == JobStatus.accepted


def test_a_gpu_job_asks_dask_for_a_gpu_worker(monkeypatch: pytest.MonkeyPatch):
    distributed = pytest.importorskip("distributed")
    submitted: list[dict] = []

    class Client:
        def submit(self, fn, task, **options):
            submitted.append(options)
            return object()

    monkeypatch.setattr(distributed, "fire_and_forget", lambda future: None)
    executor = DaskExecutor(1, "tcp://nowhere:8786", gpus=1)
    monkeypatch.setattr(executor, "_connected", Client)
    task = WorkerTask(job_id="g", attempt=1, job_dir="d", threads=1, device="cuda")
    executor.launch(task)
    executor.launch(replace(task, job_id="c", device="cpu"))
    assert [s["resources"] for s in submitted] == [{"GPU": 1}, None]
    assert executor.capacity("cuda") == 1 and executor.capacity("cpu") == 1


def test_a_gpu_worker_sees_only_its_own_gpu():
    task = WorkerTask(job_id="j", attempt=1, job_dir="d", threads=3, device="cuda", gpu=1)
    assert worker_environment(task) == {"NUMBA_NUM_THREADS": "3", "CUDA_VISIBLE_DEVICES": "1"}
    cpu = replace(task, device="cpu", gpu=None)
    assert worker_environment(cpu) == {"NUMBA_NUM_THREADS": "3"}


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


def test_capacity_bounds_the_running_attempts(store: JobStore, tmp_path: Path):
    """Never more attempts than slots; a finished job frees its slot for the oldest waiting job
    and is not resumed."""
    sched = scheduler(store, tmp_path, slots=2)
    fake: FakeExecutor = sched.executor  # type: ignore[assignment]
    ids = [new_job(store, f"j{i}") for i in range(5)]
    for _ in range(3):
        sched.tick()
    assert [t.job_id for t in fake.launched] == ids[:2]
    assert store.count(JobStatus.running) == 2 and store.count(JobStatus.accepted) == 3
    assert store.succeed(ids[1], 1, {"steps": 10})
    fake.end(ids[1])
    sched.tick()
    assert [t.job_id for t in fake.launched] == [*ids[:2], ids[2]]
    finished = store.get(ids[1])
    assert (finished.status, finished.attempt, finished.restarts) == (JobStatus.successful, 1, 0)
    assert len(fake.active()) == 2


def test_a_cancelled_job_is_not_resumed_and_its_files_wait_for_its_worker(
    store: JobStore, tmp_path: Path
):
    sched = scheduler(store, tmp_path)
    fake: FakeExecutor = sched.executor  # type: ignore[assignment]
    job_id, waiting = new_job(store, "cancelled"), new_job(store, "waiting")
    sched.tick()
    files = JobFiles.at(tmp_path / "jobs", job_id)
    files.store.mkdir(parents=True)
    store.dismiss(job_id)
    sched.tick()
    assert files.root.exists()  # its worker still runs (it stops at its next heartbeat)
    assert [t.job_id for t in fake.launched] == [job_id]  # and still holds the slot
    fake.end(job_id)
    sched.tick()
    job = store.get(job_id)
    assert (job.status, job.attempt, job.restarts) == (JobStatus.dismissed, 1, 0)
    assert not files.root.exists() and store.to_purge() == []
    assert [t.job_id for t in fake.launched] == [job_id, waiting]


def test_a_restarted_server_requeues_local_attempts(store: JobStore, tmp_path: Path):
    """Local workers die with their server: a new server re-queues the jobs left running, and
    they resume under a new attempt (not counted as a crash)."""
    left = new_job(store)
    store.claim_next()
    assert store.start_attempt(left, 1, 123) is not None
    sched = scheduler(store, tmp_path)
    sched.recover()
    assert store.get(left).status == JobStatus.accepted
    sched.tick()
    fake: FakeExecutor = sched.executor  # type: ignore[assignment]
    assert [(t.job_id, t.attempt) for t in fake.launched] == [(left, 2)]
    assert store.get(left).restarts == 0
    assert fake.launched[0].db_path == str(store.path) and fake.launched[0].server_url is None


class UnavailableExecutor(FakeExecutor):
    def __init__(self, slots: int, error: Exception) -> None:
        super().__init__(slots)
        self.error = error

    def launch(self, task: WorkerTask) -> None:
        raise self.error


def test_an_unavailable_executor_leaves_the_job_waiting(store: JobStore, tmp_path: Path):
    sched = Scheduler(store, UnavailableExecutor(2, Unavailable("cluster away")), tmp_path,
                      threads=1, checkpoint_interval=None, max_restarts=2, poll_s=0.1,
                      shutdown_s=1.0)
    a, b = new_job(store, "a"), new_job(store, "b")
    sched.tick()
    for job_id in (a, b):
        job = store.get(job_id)
        assert (job.status, job.restarts) == (JobStatus.accepted, 0)
    assert store.get(a).attempt == 1 and store.get(b).attempt == 0  # one try a tick
    sched.executor.error = RuntimeError("no processes left")  # type: ignore[attr-defined]
    sched.tick()
    job = store.get(a)
    assert job.status == JobStatus.failed and "could not start a worker" in job.message


def test_a_cancelled_detached_attempt_frees_its_slot(store: JobStore, tmp_path: Path):
    """An adopted attempt (no executor handle, only heartbeats) whose job is cancelled is
    forgotten by the executor, and its slot goes to the next job."""
    running_id, waiting = new_job(store, "running"), new_job(store, "waiting")
    store.claim_next()
    sched = remote_scheduler(store, tmp_path)
    sched.recover()
    fake: RemoteExecutor = sched.executor  # type: ignore[assignment]
    sched.tick()
    assert fake.launched == [] and set(fake.adopted) == {running_id}
    store.dismiss(running_id)
    sched.tick()
    assert fake.adopted == {}
    assert [t.job_id for t in fake.launched] == [waiting]


@dataclass
class FakeProgress:
    step: int
    n_steps: int = 100
    t: float = 0.0
    t_star: float = 0.0
    wall_s: float = 0.0
    eta_s: float | None = None
    fraction: float = 0.0
    phase: str = "stepping"


class ThreadExecutor(FakeExecutor):
    """Each attempt a thread running a fake engine under the real worker monitor, on the real
    database channel: cancellation and shutdown reach it the way they reach a worker."""

    def __init__(self, slots: int) -> None:
        super().__init__(slots)
        self.threads: dict[str, threading.Thread] = {}
        self.outcomes: dict[str, str] = {}

    def launch(self, task: WorkerTask) -> None:
        task = replace(task, beat_s=0.05)
        thread = threading.Thread(target=self._run, args=(task,))
        self.running[task.job_id] = task
        self.launched.append(task)
        self.threads[task.job_id] = thread
        thread.start()

    def _run(self, task: WorkerTask) -> None:
        channel = task.channel()
        if channel.start(1.0) is None:
            self.outcomes[task.job_id] = "refused"
            return
        stop = threading.Event()
        monitor = Monitor(channel, task, stop)
        monitor.start()
        step = 0
        while not stop.wait(0.01) and step < 10_000:
            step += 1
            monitor.report(FakeProgress(step))
        monitor.close()
        self.outcomes[task.job_id] = "stopped" if stop.is_set() else "ran out"

    def reap(self) -> list[WorkerTask]:
        for job_id, thread in list(self.threads.items()):
            if not thread.is_alive():
                del self.threads[job_id]
                self.ended.append(self.running.pop(job_id))
        return super().reap()

    def close(self, timeout: float) -> None:
        for thread in self.threads.values():
            thread.join(timeout)
        super().close(timeout)


def wait_for(condition, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)


def test_cancellation_reaches_the_worker(store: JobStore, tmp_path: Path):
    """Dismissing a running job: the worker's next heartbeat says so, it stops, the executor
    reports it ended and the scheduler purges the job's files instead of resuming it."""
    sched = Scheduler(store, ThreadExecutor(1), tmp_path, threads=1, checkpoint_interval=None,
                      max_restarts=2, poll_s=0.1, shutdown_s=2.0)
    fake: ThreadExecutor = sched.executor  # type: ignore[assignment]
    job_id = new_job(store)
    sched.tick()
    JobFiles.at(tmp_path / "jobs", job_id).root.mkdir(parents=True)
    wait_for(lambda: store.get(job_id).step > 0)  # progress arrives through the heartbeats
    assert store.get(job_id).worker_pid is not None
    store.dismiss(job_id)
    wait_for(lambda: job_id in fake.outcomes)
    assert fake.outcomes[job_id] == "stopped"
    sched.tick()
    assert store.get(job_id).status == JobStatus.dismissed
    assert not JobFiles.at(tmp_path / "jobs", job_id).root.exists()
    assert fake.active() == []


def test_a_stopping_server_hands_its_running_jobs_back(store: JobStore, tmp_path: Path):
    """``stop`` re-queues the running jobs (no crash counted); their workers see that the job
    is no longer theirs and leave, and the next server resumes them."""
    sched = Scheduler(store, ThreadExecutor(2), tmp_path, threads=1, checkpoint_interval=None,
                      max_restarts=2, poll_s=0.05, shutdown_s=5.0)
    fake: ThreadExecutor = sched.executor  # type: ignore[assignment]
    ids = [new_job(store, f"j{i}") for i in range(2)]
    sched.start()
    wait_for(lambda: all(store.get(j).step > 0 for j in ids))
    sched.stop()
    assert fake.outcomes == {j: "stopped" for j in ids}
    for job_id in ids:
        job = store.get(job_id)
        assert (job.status, job.attempt, job.restarts) == (JobStatus.accepted, 1, 0)
