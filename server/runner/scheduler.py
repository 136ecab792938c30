"""The scheduler: the server's one background thread between the job store and an executor.

Each tick it settles the attempts the executor reports ended (a worker that left without a final
state has its job re-queued, or failed after ``max_restarts``), re-queues jobs whose worker went
silent, purges the files of dismissed and expired jobs, and fills the executor's free slots from
the queue, oldest first: CPU slots with CPU jobs, each GPU with one GPU job (a local worker is given
the ordinal of its GPU).
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

from pipebed import storage
from pipebed.server.db.jobstore import JobStore
from pipebed.server.db.records import JobRecord, JobStatus
from pipebed.server.files import DiskReserve, JobFiles, disk_full, exclusive
from pipebed.server.runner.attempts import attempt_secret
from pipebed.server.runner.executors import Executor, Unavailable
from pipebed.server.runner.worker import WorkerTask

log = logging.getLogger("pipebed.server")


class Scheduler:
    """The server's one background thread: queue to executor, dead workers back to the queue."""

    def __init__(
        self,
        store: JobStore,
        executor: Executor,
        data_dir: Path,
        *,
        results_dir: storage.Place | None = None,
        attempt_key: bytes = b"",
        server_url: str | None = None,
        threads: int,
        checkpoint_interval: float | None,
        max_restarts: int,
        poll_s: float,
        shutdown_s: float,
        heartbeat_timeout_s: float = 60.0,
        retention_s: float | None = None,
        max_history: int = 10_000,
    ) -> None:
        self.store, self.executor, self.data_dir = store, executor, Path(data_dir)
        self.results_dir = storage.location(results_dir or self.data_dir / "jobs")
        self.attempt_key, self.server_url = attempt_key, server_url
        if executor.remote and server_url is None:
            raise ValueError(f"the {executor.name} executor needs the URL workers reach")
        self.threads, self.checkpoint_interval = threads, checkpoint_interval
        self.max_restarts, self.poll_s, self.shutdown_s = max_restarts, poll_s, shutdown_s
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.retention_s, self.max_history = retention_s, max_history
        self.reserve = DiskReserve(self.data_dir)
        self._unsettled: list[WorkerTask] = []
        """Ended attempts whose job could not be updated yet (a full disk): retried each tick."""
        self._halt = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="pipebed-scheduler", daemon=True)

    def start(self) -> None:
        self.recover()
        self._thread.start()

    def recover(self) -> None:
        """Start the executor with the jobs an earlier server left running: taken over when
        their attempts outlive the server, else re-queued (they resume from a checkpoint)."""
        self.results_dir.mkdir(parents=True, exist_ok=True)
        if not self.executor.outlives_server:
            recovered = self.store.requeue_all_running()
            if recovered:
                log.info("re-queued %d job(s) left running by an earlier server", recovered)
            self.executor.start()
            return
        self.executor.start()
        for job in self.store.running():
            self.executor.adopt(self._task(job))
            log.info("job %s attempt %d: taken over from an earlier server", job.id, job.attempt)

    def stop(self) -> None:
        """Stop claiming. Local workers hand their jobs back to the queue (they checkpoint) and
        are waited for; attempts that outlive the server run on, for the next server."""
        self._halt.set()
        self._thread.join()
        if not self.executor.outlives_server:
            for task in self.executor.active():
                self.store.requeue(task.job_id, task.attempt, crashed=False)
        self.executor.close(self.shutdown_s)

    def _loop(self) -> None:
        while not self._halt.is_set():
            try:
                self.tick()
            except Exception:
                log.exception("scheduler tick failed")
            self._halt.wait(self.poll_s)

    def tick(self) -> None:
        ended, self._unsettled = self._unsettled + self.executor.reap(), []
        for task in ended:
            try:
                self._ended(task)
            except Exception as exc:
                self._unsettled.append(task)
                if disk_full(exc):
                    self.reserve.release()
                raise
        self._settle_detached()
        self._stale()
        self._purge()
        self.reserve.ensure()
        for device in ("cpu", "cuda"):
            self._fill(device)

    def _fill(self, device: str) -> None:
        """Claim jobs for ``device`` while the executor has slots for it free."""
        while not self._halt.is_set():
            busy = [task for task in self.executor.active() if task.device == device]
            if len(busy) >= self.executor.capacity(device):
                return
            gpu = None
            if device == "cuda" and not self.executor.remote:
                gpu = min(set(range(self.executor.gpus)) - {task.gpu for task in busy})
            job = self.store.claim_next(device)
            if job is None or not self._launch(job, gpu):
                return

    def _task(self, job: JobRecord, gpu: int | None = None) -> WorkerTask:
        job_dir = str(JobFiles.at(self.results_dir, job.id).root)
        common = {"job_id": job.id, "attempt": job.attempt, "job_dir": job_dir,
                  "threads": self.threads, "checkpoint_interval": self.checkpoint_interval,
                  "device": job.device}
        if self.executor.remote:
            assert self.server_url is not None
            secret = attempt_secret(self.attempt_key, job.id, job.attempt)
            return WorkerTask(**common, server_url=self.server_url, secret=secret)
        return WorkerTask(
            **common,
            gpu=gpu,
            db_path=str(self.store.path),
            reserve_dir=str(self.data_dir),
            parent_pid=self.executor.local_parent,
        )

    def _launch(self, job: JobRecord, gpu: int | None = None) -> bool:
        """Start the job's attempt (on GPU ``gpu`` of this host, for a local GPU job); False
        when the executor is unavailable (the job waits)."""
        task = self._task(job, gpu)
        try:
            self.executor.launch(task)
        except Unavailable as exc:
            log.warning("job %s waits: %s", job.id, exc)
            self.store.requeue(job.id, job.attempt, crashed=False)
            return False
        except Exception as exc:
            log.exception("job %s: could not start a worker", job.id)
            self.store.fail(job.id, f"could not start a worker: {exc}", job.attempt)
        return True

    def _settle_detached(self) -> None:
        """Detached attempts whose job has moved on (finished, re-queued) free their slot."""
        for task in self.executor.detached():
            job = self.store.get(task.job_id)
            if job is None or job.status != JobStatus.running or job.attempt != task.attempt:
                self.executor.forget(task.job_id)

    def _ended(self, task: WorkerTask) -> None:
        """A worker left. If it did not finish the job, the job resumes from its checkpoint."""
        job = self.store.get(task.job_id)
        if job is None or job.status != JobStatus.running or job.attempt != task.attempt:
            return
        if job.restarts >= self.max_restarts:
            self.store.fail(
                job.id, f"the worker died {job.restarts + 1} times; giving up", task.attempt
            )
        elif self.store.requeue(job.id, task.attempt, crashed=True):
            log.warning("job %s: worker died; resuming from its last checkpoint", job.id)

    def _stale(self) -> None:
        """Running jobs without a heartbeat for ``heartbeat_timeout_s``: a worker that died
        unseen (a lost host, a dropped task) or hangs. The job resumes from its checkpoint, or
        fails after ``max_restarts``; a hanging worker sees that the job is no longer its own.
        An attempt that has not started and that the executor still tracks waits for a worker
        (a Dask task queued behind others) and is left alone: the executor reports it if it is
        lost (Dask re-schedules the tasks of a worker it loses, ``worker-ttl`` bounds that)."""
        waiting = {(t.job_id, t.attempt) for t in self.executor.active()}
        waiting -= {(t.job_id, t.attempt) for t in self.executor.detached()}
        for job in self.store.stale(time.time() - self.heartbeat_timeout_s):
            if job.worker_pid is None and (job.id, job.attempt) in waiting:
                continue  # not started: queued for a free worker, which the executor tracks
            log.warning("job %s: no heartbeat for %.0f s", job.id, self.heartbeat_timeout_s)
            self._ended(self._task(job))
            self.executor.forget(job.id)

    def _purge(self) -> None:
        """Free the files of dismissed jobs once no worker holds them, and forget finished jobs
        past the retention time or beyond the history kept (files and record)."""
        busy = {task.job_id for task in self.executor.active()}
        for job_id in self.store.to_purge():
            if job_id not in busy and self._remove_files(job_id):
                self.store.mark_purged(job_id)
        before = None if self.retention_s is None else time.time() - self.retention_s
        for job_id in self.store.expired(before, self.max_history):
            if job_id not in busy and self._remove_files(job_id):
                self.store.delete(job_id)

    def _remove_files(self, job_id: str) -> bool:
        """Delete a job's folder under its lock; False while a worker still holds it."""
        files = JobFiles.at(self.results_dir, job_id)
        if files.root.exists():
            with exclusive(files.lock) as locked:
                if not locked:
                    return False
                storage.remove(files.root)
        return True
