"""Where jobs run: local spawned worker processes (default) or a Dask distributed cluster.

An executor only starts attempts and reports which have ended; the ``Scheduler`` thread owns the
job semantics (claiming from the queue, re-queueing a dead worker's job, purging dismissed jobs),
so both executors behave the same. Workers speak the attempt protocol (``server/attempts.py``):
local workers on the database, Dask workers over the server's internal HTTP routes, so that only
the server's process opens the database.

Dask attempts outlive the server and the Dask scheduler: they are submitted fire-and-forget, a
restarted server takes over the jobs left running (their workers report to it), and an attempt
whose Dask future was lost with a restarting scheduler runs on, watched by its heartbeats.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import threading
import time
from abc import ABC, abstractmethod
from multiprocessing.process import BaseProcess
from pathlib import Path
from typing import Any

from pipebed import storage
from pipebed.server.attempts import attempt_secret
from pipebed.server.jobs import (
    DiskReserve,
    JobFiles,
    JobRecord,
    JobStatus,
    JobStore,
    disk_full,
    exclusive,
)
from pipebed.server.worker import WorkerTask, run_job

log = logging.getLogger("pipebed.server")


class Unavailable(RuntimeError):
    """The executor cannot start attempts now (its cluster is unreachable); try again later."""


class Executor(ABC):
    """Runs worker attempts; at most ``slots`` at a time."""

    name: str
    outlives_server = False
    """Whether attempts keep running when the server stops (their jobs are then taken over by
    the next server instead of re-queued)."""
    remote = False
    """Whether workers reach the server over HTTP (they may run on other hosts)."""

    def __init__(self, slots: int) -> None:
        self.slots = slots

    @abstractmethod
    def start(self) -> None: ...

    @abstractmethod
    def launch(self, task: WorkerTask) -> None: ...

    @abstractmethod
    def reap(self) -> list[WorkerTask]:
        """The attempts whose worker has ended (for whatever reason) since the last call."""

    @abstractmethod
    def active(self) -> list[WorkerTask]: ...

    @abstractmethod
    def close(self, timeout: float) -> None:
        """Wait up to ``timeout`` s for the workers to leave (they were told to), then end them."""

    @property
    def local_parent(self) -> int | None:
        """The pid workers watch to stop when the server dies (local processes only)."""
        return None

    def adopt(self, task: WorkerTask) -> None:
        """Count an attempt started by an earlier server as running (``outlives_server``)."""
        raise NotImplementedError

    def detached(self) -> list[WorkerTask]:
        """Running attempts that the executor no longer tracks (watched by heartbeats only)."""
        return []

    def forget(self, job_id: str) -> None:  # noqa: B027 - most executors track nothing more
        """Stop counting the attempt of a job that has moved on (re-queued, finished) while
        its worker may still be there; by default the executor waits for the worker to end."""


class LocalExecutor(Executor):
    """Worker processes from the multiprocessing *spawn* context (no fork of a threaded server)."""

    name = "local"

    def __init__(self, slots: int) -> None:
        super().__init__(slots)
        self._ctx = multiprocessing.get_context("spawn")
        self._procs: dict[str, tuple[WorkerTask, BaseProcess]] = {}

    def start(self) -> None:
        pass

    @property
    def local_parent(self) -> int | None:
        return os.getpid()

    def launch(self, task: WorkerTask) -> None:
        proc = self._ctx.Process(
            target=run_job, args=(task,), name=f"pipebed-job-{task.job_id}", daemon=True
        )
        proc.start()
        self._procs[task.job_id] = (task, proc)
        log.info("job %s attempt %d: worker pid %s", task.job_id, task.attempt, proc.pid)

    def reap(self) -> list[WorkerTask]:
        ended = [job_id for job_id, (_, proc) in self._procs.items() if not proc.is_alive()]
        tasks = []
        for job_id in ended:
            task, proc = self._procs.pop(job_id)
            proc.join()
            log.info("job %s attempt %d: worker exit code %s", job_id, task.attempt, proc.exitcode)
            tasks.append(task)
        return tasks

    def active(self) -> list[WorkerTask]:
        return [task for task, _ in self._procs.values()]

    def close(self, timeout: float) -> None:
        procs = [proc for _, proc in self._procs.values()]
        for proc in procs:
            proc.join(timeout / max(1, len(procs)))
        for proc in procs:
            if proc.is_alive():
                proc.kill()
                proc.join()
        self._procs.clear()


class DaskExecutor(Executor):
    """Each attempt is one Dask task, on workers that share only the network (to the server and
    the scheduler) and the results directory with the server."""

    name = "dask"
    outlives_server = True
    remote = True

    def __init__(self, slots: int, address: str, connect_s: float = 30.0) -> None:
        super().__init__(slots)
        self.address, self.connect_s = address, connect_s
        self._client: Any = None
        self._futures: dict[str, tuple[WorkerTask, Any]] = {}  # distributed.Future or None

    def start(self) -> None:
        from distributed import Client

        self._client = Client(self.address, timeout=self.connect_s, set_as_default=False)
        log.info("dask scheduler %s", self.address)

    def _connected(self) -> Any:
        """The client, made again when it gave up on a scheduler that was away too long."""
        from distributed import Client

        if self._client.status == "closed":
            try:
                self._client = Client(self.address, timeout=5, set_as_default=False)
            except (OSError, TimeoutError) as exc:
                raise Unavailable(f"dask scheduler {self.address}: {exc}") from exc
        if self._client.status != "running":
            raise Unavailable(f"dask scheduler {self.address}: {self._client.status}")
        return self._client

    def launch(self, task: WorkerTask) -> None:
        from distributed import fire_and_forget

        key = f"pipebed-{task.job_id}-{task.attempt}"
        future = self._connected().submit(run_job, task, key=key, pure=False)
        fire_and_forget(future)  # runs on even when this server goes away
        self._futures[task.job_id] = (task, future)

    def adopt(self, task: WorkerTask) -> None:
        self._futures[task.job_id] = (task, None)

    def reap(self) -> list[WorkerTask]:
        ended = [job_id for job_id, (_, fut) in self._futures.items()
                 if fut is not None and fut.done()]
        tasks = []
        for job_id in ended:
            task, future = self._futures.pop(job_id)
            if future.status == "cancelled":
                # The scheduler connection was lost (a restart): the task may run on; its
                # heartbeats (or their absence) decide.
                log.warning("job %s attempt %d: dask lost track of the task; watching its "
                            "heartbeats", job_id, task.attempt)
                self._futures[job_id] = (task, None)
                continue
            if future.status == "error":
                log.warning(
                    "job %s attempt %d: dask task failed: %r",
                    job_id,
                    task.attempt,
                    future.exception(),
                )
            tasks.append(task)
        return tasks

    def active(self) -> list[WorkerTask]:
        return [task for task, _ in self._futures.values()]

    def detached(self) -> list[WorkerTask]:
        return [task for task, fut in self._futures.values() if fut is None]

    def forget(self, job_id: str) -> None:
        self._futures.pop(job_id, None)

    def close(self, timeout: float) -> None:
        """Leave the attempts running (fire-and-forget): the next server takes them over."""
        self._futures.clear()
        self._client.close()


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
        while len(self.executor.active()) < self.executor.slots and not self._halt.is_set():
            job = self.store.claim_next()
            if job is None or not self._launch(job):
                break

    def _task(self, job: JobRecord) -> WorkerTask:
        job_dir = str(JobFiles.at(self.results_dir, job.id).root)
        if self.executor.remote:
            assert self.server_url is not None
            secret = attempt_secret(self.attempt_key, job.id, job.attempt)
            return WorkerTask(job_id=job.id, attempt=job.attempt, job_dir=job_dir,
                              threads=self.threads, checkpoint_interval=self.checkpoint_interval,
                              server_url=self.server_url, secret=secret)
        return WorkerTask(
            job_id=job.id,
            attempt=job.attempt,
            job_dir=job_dir,
            threads=self.threads,
            checkpoint_interval=self.checkpoint_interval,
            db_path=str(self.store.path),
            reserve_dir=str(self.data_dir),
            parent_pid=self.executor.local_parent,
        )

    def _launch(self, job: JobRecord) -> bool:
        """Start the job's attempt; False when the executor is unavailable (the job waits)."""
        task = self._task(job)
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
