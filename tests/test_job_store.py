"""The job store's state machine, in process: claim, start, heartbeat, re-queue, the attempt
fence, cancel (dismiss), finish, a server restart and the clean-up queries.

Every worker write names its attempt; these tests check that a write of any other attempt, or
of a job that is no longer running, changes nothing."""

from __future__ import annotations

import json
import sqlite3
import threading
import time
from pathlib import Path

import pytest

from pipebed.server.db.jobstore import JobStore
from pipebed.server.db.records import JobRecord, JobStatus

PROGRESS = {"step": 4, "n_steps": 20, "t": 0.5, "t_star": 1.5, "wall_s": 3.0, "eta_s": 12.0,
            "fraction": 0.2}


@pytest.fixture()
def store(tmp_path: Path) -> JobStore:
    return JobStore(tmp_path / "jobs.sqlite")


def new_job(store: JobStore, name: str = "job") -> str:
    job = store.create(name, json.dumps({"name": name}), 1000, 10)
    assert job is not None and job.status == JobStatus.accepted and job.attempt == 0
    return job.id


def running(store: JobStore, name: str = "job", pid: int = 7) -> JobRecord:
    """A job claimed and started by a worker of pid ``pid``."""
    job_id = new_job(store, name)
    claimed = store.claim_next()
    assert claimed is not None and claimed.id == job_id
    started = store.start_attempt(job_id, claimed.attempt, pid)
    assert started is not None
    return started


def same_row(a: JobRecord | None, b: JobRecord | None) -> bool:
    return a is not None and b is not None and a == b


def test_claims_take_the_oldest_job_under_a_new_attempt(store: JobStore):
    assert store.claim_next() is None
    first, second = new_job(store, "first"), new_job(store, "second")
    claimed = store.claim_next()
    assert claimed is not None and claimed.id == first
    assert (claimed.status, claimed.attempt, claimed.worker_pid) == (JobStatus.running, 1, None)
    assert claimed.started is not None and claimed.heartbeat is not None
    assert store.claim_next().id == second  # type: ignore[union-attr]
    assert store.claim_next() is None
    assert store.count(JobStatus.running) == 2 and store.count(JobStatus.accepted) == 0


def test_concurrent_claims_take_each_job_once(tmp_path: Path):
    """Several threads (each with its own connection) claim at once: no job twice."""
    store = JobStore(tmp_path / "jobs.sqlite")
    ids = {new_job(store, f"j{i}") for i in range(40)}
    claims: list[str] = []
    lock = threading.Lock()

    def claimer() -> None:
        mine = JobStore(store.path)
        while (job := mine.claim_next()) is not None:
            with lock:
                claims.append(job.id)

    threads = [threading.Thread(target=claimer) for _ in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert sorted(claims) == sorted(ids)
    assert all(store.get(j).attempt == 1 for j in ids)  # type: ignore[union-attr]


def test_an_attempt_starts_once_and_only_while_it_is_the_jobs(store: JobStore):
    job_id = new_job(store)
    assert store.start_attempt(job_id, 1, 5) is None  # accepted, not claimed yet
    store.claim_next()
    assert store.start_attempt(job_id, 2, 5) is None  # not this attempt
    assert store.start_attempt(job_id, 1, 5).worker_pid == 5  # type: ignore[union-attr]
    assert store.start_attempt(job_id, 1, 6) is None  # a second start of the same attempt
    assert store.get(job_id).worker_pid == 5  # type: ignore[union-attr]


def test_a_heartbeat_records_progress_for_its_own_attempt_only(store: JobStore):
    job = running(store)
    before = store.get(job.id)
    time.sleep(0.01)
    assert store.heartbeat(job.id, 1, None)  # liveness only: the progress stays
    beaten = store.get(job.id)
    assert beaten.heartbeat > before.heartbeat and beaten.updated == before.updated  # type: ignore
    assert beaten.step == 0
    assert store.heartbeat(job.id, 1, {**PROGRESS, "message": "running"})
    job = store.get(job.id)
    assert (job.step, job.n_steps, job.t_star, job.eta_s, job.fraction, job.message) == (
        4, 20, 1.5, 12.0, 0.2, "running")
    assert store.heartbeat(job.id, 1, PROGRESS)  # no message: the last one stays
    assert store.get(job.id).message == "running"  # type: ignore[union-attr]
    untouched = store.get(job.id)
    assert not store.heartbeat(job.id, 2, {**PROGRESS, "step": 9})
    assert same_row(store.get(job.id), untouched)


def test_a_stale_attempt_cannot_write(store: JobStore):
    """After a re-queue and a new claim the old attempt's worker may still be running: none of
    its writes lands, the new attempt's do."""
    job = running(store)
    assert store.heartbeat(job.id, 1, PROGRESS)
    assert store.requeue(job.id, 1, crashed=True)
    assert store.claim_next().attempt == 2  # type: ignore[union-attr]
    before = store.get(job.id)
    assert store.start_attempt(job.id, 1, 99) is None
    assert not store.heartbeat(job.id, 1, {**PROGRESS, "step": 19})
    assert not store.heartbeat(job.id, 1, None)
    assert not store.succeed(job.id, 1, {"late": True})
    assert not store.fail(job.id, "late", 1)
    assert not store.requeue(job.id, 1, crashed=True)
    assert same_row(store.get(job.id), before)
    assert store.start_attempt(job.id, 2, 8) is not None
    assert store.succeed(job.id, 2, {"steps": 10})
    assert json.loads(store.get(job.id).summary) == {"steps": 10}  # type: ignore[arg-type]


def test_a_requeued_job_keeps_its_place_and_counts_crashes_only(store: JobStore):
    job = running(store, "old")
    later = new_job(store, "later")
    assert not store.requeue(later, 0, crashed=True)  # not running
    assert store.requeue(job.id, 1, crashed=False)  # a shutdown: not a crash
    requeued = store.get(job.id)
    assert (requeued.status, requeued.restarts, requeued.worker_pid) == (  # type: ignore
        JobStatus.accepted, 0, None)
    assert not store.requeue(job.id, 1, crashed=True)  # already back in the queue
    again = store.claim_next()
    assert again.id == job.id and again.attempt == 2  # type: ignore[union-attr]
    assert again.started == job.started  # type: ignore[union-attr]
    assert store.requeue(job.id, 2, crashed=True)
    assert store.get(job.id).restarts == 1  # type: ignore[union-attr]


def test_requeue_after_the_heartbeat_timeout(store: JobStore):
    """``stale`` lists the running jobs that have not beaten since a time; the scheduler
    re-queues those, and the silent attempt has lost the job."""
    silent, alive = running(store, "silent"), running(store, "alive", pid=8)
    new_job(store, "waiting")
    time.sleep(0.05)
    cutoff = time.time()
    assert store.heartbeat(alive.id, 1, None)
    stale = store.stale(cutoff)
    assert [job.id for job in stale] == [silent.id]
    assert store.requeue(silent.id, stale[0].attempt, crashed=True)
    assert not store.heartbeat(silent.id, 1, None)
    assert store.stale(cutoff) == []
    assert store.get(silent.id).restarts == 1  # type: ignore[union-attr]


def test_dismissing_an_accepted_job_cancels_it_before_it_starts(store: JobStore):
    job_id = new_job(store)
    dismissed = store.dismiss(job_id)
    assert dismissed.status == JobStatus.dismissed  # type: ignore[union-attr]
    assert dismissed.message == "cancelled before it started"  # type: ignore[union-attr]
    assert dismissed.finished is not None  # type: ignore[union-attr]
    assert store.claim_next() is None
    assert store.dismiss("no-such-job") is None


def test_dismissing_a_running_job_stops_its_worker(store: JobStore):
    job = running(store)
    dismissed = store.dismiss(job.id)
    assert dismissed.status == JobStatus.dismissed  # type: ignore[union-attr]
    assert dismissed.message == "cancelled while running"  # type: ignore[union-attr]
    # The worker learns at its next heartbeat that the job is no longer its own.
    assert not store.heartbeat(job.id, 1, PROGRESS)
    assert not store.succeed(job.id, 1, {"steps": 10})
    assert not store.fail(job.id, "stopped", 1)
    assert not store.requeue(job.id, 1, crashed=True)
    assert store.get(job.id).status == JobStatus.dismissed  # type: ignore[union-attr]
    assert store.to_purge() == [job.id]
    store.mark_purged(job.id)
    assert store.to_purge() == []


def test_dismissing_a_finished_job_keeps_its_end(store: JobStore):
    job = running(store)
    assert store.succeed(job.id, 1, {"steps": 10})
    done = store.get(job.id)
    time.sleep(0.01)
    again = store.dismiss(job.id)
    assert again.message == "dismissed" and again.finished == done.finished  # type: ignore
    assert store.dismiss(job.id).updated == again.updated  # type: ignore[union-attr]


def test_finishing_ends_the_attempt(store: JobStore):
    ok, bad = running(store, "ok"), running(store, "bad", pid=9)
    assert store.succeed(ok.id, 1, {"mean": {"flow_rate": 1.0}})
    job = store.get(ok.id)
    assert (job.status, job.fraction, job.eta_s, job.worker_pid, job.message) == (  # type: ignore
        JobStatus.successful, 1.0, 0.0, None, "finished")
    assert job.finished is not None  # type: ignore[union-attr]
    assert store.fail(bad.id, "ValueError: no", 1)
    assert store.get(bad.id).message == "ValueError: no"  # type: ignore[union-attr]
    for job_id in (ok.id, bad.id):  # a finished job takes no more worker writes
        assert not store.heartbeat(job_id, 1, None)
        assert not store.succeed(job_id, 1, {})
        assert not store.fail(job_id, "again", 1)
        assert not store.requeue(job_id, 1, crashed=True)
    assert store.get(ok.id).status == JobStatus.successful  # type: ignore[union-attr]
    assert store.get(bad.id).status == JobStatus.failed  # type: ignore[union-attr]


def test_a_restart_requeues_the_running_jobs(store: JobStore):
    """A new server on the same database puts the jobs left running back in the queue; they
    resume under a new attempt and the old attempts' workers have lost them."""
    first, second = running(store, "a"), running(store, "b", pid=8)
    finished = running(store, "c", pid=9)
    assert store.succeed(finished.id, 1, {})
    waiting = new_job(store, "d")
    restarted = JobStore(store.path)
    assert restarted.requeue_all_running() == 2
    for job_id in (first.id, second.id):
        job = restarted.get(job_id)
        assert (job.status, job.worker_pid, job.restarts) == (  # type: ignore[union-attr]
            JobStatus.accepted, None, 0)
    assert restarted.get(finished.id).status == JobStatus.successful  # type: ignore[union-attr]
    claimed = [restarted.claim_next() for _ in range(3)]
    assert [job.id for job in claimed] == [first.id, second.id, waiting]  # type: ignore
    assert [job.attempt for job in claimed] == [2, 2, 1]  # type: ignore[union-attr]
    assert not store.heartbeat(first.id, 1, None)


def test_an_adopting_restart_keeps_the_attempts_and_restarts_their_clock(store: JobStore):
    """With attempts that outlive the server (Dask) the jobs stay running under their attempt;
    their heartbeat clock restarts so that they are not stale at once."""
    job = running(store)
    with sqlite3.connect(store.path) as conn:
        conn.execute("UPDATE jobs SET heartbeat = heartbeat - 3600 WHERE id = ?", (job.id,))
    assert [j.id for j in store.stale(time.time() - 60)] == [job.id]
    adopted = JobStore(store.path).running()
    assert [(j.id, j.attempt, j.status) for j in adopted] == [(job.id, 1, JobStatus.running)]
    assert store.stale(time.time() - 60) == []
    assert store.heartbeat(job.id, 1, None)


def test_the_queue_limit_is_checked_in_the_insert(store: JobStore):
    assert store.create("a", "{}", 1, 1, max_queued=1) is not None
    assert store.create("b", "{}", 1, 1, max_queued=1) is None
    assert store.count(JobStatus.accepted) == 1
    store.claim_next()
    assert store.create("b", "{}", 1, 1, max_queued=1) is not None


def test_listing_filters_and_pages_newest_first(store: JobStore):
    ids = [new_job(store, f"j{i}") for i in range(5)]
    store.claim_next()
    assert [j.id for j in store.list()] == ids[::-1]
    assert [j.id for j in store.list([JobStatus.running])] == [ids[0]]
    assert [j.id for j in store.list(limit=2, offset=1)] == ids[3:1:-1]
    assert [j.id for j in store.get_many([ids[3], "missing", ids[1]])] == [ids[3], ids[1]]


def test_expired_counts_finished_jobs_only(store: JobStore):
    done = []
    for name in ("a", "b", "c"):
        job = running(store, name)
        assert store.succeed(job.id, 1, {})
        done.append(job.id)
        time.sleep(0.01)
    live = running(store, "live")
    assert set(store.expired(None, keep=1)) == set(done[:2])
    cutoff = store.get(done[1]).finished + 1e-6  # type: ignore[operator]
    assert set(store.expired(cutoff, keep=10)) == set(done[:2])
    assert live.id not in store.expired(time.time() + 1, keep=0)
    store.delete(done[0])
    assert store.get(done[0]) is None


def test_claims_are_per_device_and_an_older_database_opens(tmp_path: Path):
    path = tmp_path / "jobs.sqlite"
    store = JobStore(path)
    gpu = store.create("gpu", "{}", 1, 1, device="cuda")
    cpu = store.create("cpu", "{}", 1, 1)
    assert gpu is not None and cpu is not None and gpu.device == "cuda" and cpu.device == "cpu"
    assert store.claim_next().id == cpu.id  # type: ignore[union-attr]
    assert store.claim_next() is None
    assert store.claim_next("cuda").id == gpu.id  # type: ignore[union-attr]
    # A database written before jobs had a device: its jobs ran on CPUs, and it still opens.
    old = tmp_path / "old.sqlite"
    conn = sqlite3.connect(old)
    conn.execute(f"ATTACH DATABASE '{path}' AS new")
    conn.execute("CREATE TABLE jobs AS SELECT * FROM new.jobs")
    conn.execute("ALTER TABLE jobs DROP COLUMN device")
    conn.execute("UPDATE jobs SET status = 'accepted', attempt = 0")
    conn.commit()
    conn.close()
    reopened = JobStore(old)
    assert {j.device for j in reopened.list()} == {"cpu"}
    assert reopened.claim_next("cuda") is None
    assert reopened.claim_next() is not None
