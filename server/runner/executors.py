"""Where jobs run: local spawned worker processes (default) or a Dask distributed cluster.

An executor only starts attempts and reports which have ended; the ``Scheduler`` thread
(``scheduler.py``) owns the job semantics (claiming from the queue, re-queueing a dead worker's
job, purging dismissed jobs), so both executors behave the same. Workers speak the attempt
protocol (``attempts.py``): local workers on the database, Dask workers over the server's
internal HTTP routes, so that only the server's process opens the database.

Dask attempts outlive the server and the Dask scheduler: they are submitted fire-and-forget, a
restarted server takes over the jobs left running (their workers report to it), and an attempt
whose Dask future was lost with a restarting scheduler runs on, watched by its heartbeats.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
from abc import ABC, abstractmethod
from multiprocessing.process import BaseProcess
from typing import Any

from pipebed.server.runner.worker import WorkerTask, run_job

log = logging.getLogger("pipebed.server")


class Unavailable(RuntimeError):
    """The executor cannot start attempts now (its cluster is unreachable); try again later."""


class Executor(ABC):
    """Runs worker attempts: at most ``slots`` CPU jobs and ``gpus`` GPU jobs at a time."""

    name: str
    outlives_server = False
    """Whether attempts keep running when the server stops (their jobs are then taken over by
    the next server instead of re-queued)."""
    remote = False
    """Whether workers reach the server over HTTP (they may run on other hosts)."""

    def __init__(self, slots: int, gpus: int = 0) -> None:
        self.slots, self.gpus = slots, gpus

    def capacity(self, device: str) -> int:
        """How many attempts of jobs on ``device`` (``cpu``, ``cuda``) may run at once."""
        return self.gpus if device == "cuda" else self.slots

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

    def __init__(self, slots: int, gpus: int = 0) -> None:
        super().__init__(slots, gpus)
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

    def __init__(self, slots: int, address: str, connect_s: float = 30.0, gpus: int = 0) -> None:
        super().__init__(slots, gpus)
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
        # A GPU job goes to a worker started with ``--resources GPU=1``, one such job at a time.
        resources = {"GPU": 1} if task.device == "cuda" else None
        future = self._connected().submit(run_job, task, key=key, pure=False, resources=resources)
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
