"""Runs one attempt of one job: the engine into the job's store, progress to the server.

The same function runs in a spawned local process and as a Dask task on any host. It needs the
job's folder (under the results directory) and a channel of the attempt protocol
(``server/runner/attempts.py``): the database for a local worker, the server's internal HTTP
routes for a Dask worker, which never opens the database. The engine is imported here, after
the Numba thread count is set.
"""

from __future__ import annotations

import logging
import os
import signal
import threading
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipebed import storage
from pipebed.server.files import JobFiles, disk_full, exclusive
from pipebed.server.runner.attempts import Channel, DatabaseChannel, HttpChannel

log = logging.getLogger("pipebed.worker")

PROGRESS_FIELDS = ("step", "n_steps", "t", "t_star", "wall_s", "eta_s", "fraction")
PHASE_MESSAGES = {
    "compiling": "compiling: building the simulation and compiling (or loading) the kernels",
    "stepping": "running",
}
"""The job's status message for each phase of the engine's progress (``engine.run``)."""


@dataclass(frozen=True)
class WorkerTask:
    """What a worker needs to run one attempt (picklable for spawn and Dask)."""

    job_id: str
    attempt: int
    job_dir: str
    threads: int
    checkpoint_interval: float | None = None
    # ``cuda`` jobs take a GPU slot; a local worker sees only its own GPU (``gpu``, an ordinal of
    # the host's), a Dask worker the one it was started with.
    device: str = "cpu"
    gpu: int | None = None
    # The channel: the database (a local worker) or the server's URL and this attempt's secret.
    db_path: str | None = None
    reserve_dir: str | None = None
    server_url: str | None = None
    secret: str = ""
    # Local workers stop (with a checkpoint) when the server that spawned them is gone.
    parent_pid: int | None = None
    beat_s: float = 0.5
    # A worker process told to stop leaves by itself at the next step boundary; if a long step
    # (or compilation) keeps it longer, it exits: at once when its job was cancelled (its files
    # go, nothing is left to save), after ``stop_grace_s`` otherwise (the job resumes from its
    # last checkpoint).
    cancel_grace_s: float = 0.0
    stop_grace_s: float = 10.0
    # How long the claim and the final status are tried again while the server is unreachable.
    report_s: float = 120.0

    def channel(self) -> Channel:
        if self.server_url is not None:
            return HttpChannel(self.job_id, self.attempt, self.server_url, self.secret)
        if self.db_path is None:
            raise ValueError("a worker task needs a server URL or a database")
        reserve = Path(self.reserve_dir or Path(self.db_path).parent)
        return DatabaseChannel(self.job_id, self.attempt, Path(self.db_path), reserve)


class Monitor(threading.Thread):
    """Heartbeat thread: writes the latest progress and decides when the engine must stop.

    It stops the run when the job is no longer this attempt's (cancelled, dismissed, re-queued by
    a server shutdown or restart) and when the parent server died.
    """

    def __init__(self, channel: Channel, task: WorkerTask, stop: threading.Event) -> None:
        super().__init__(name=f"pipebed-monitor-{task.job_id}", daemon=True)
        self.channel, self.task, self.stop = channel, task, stop
        self._latest: dict[str, Any] | None = None
        self._done = threading.Event()
        self._deadline: float | None = None

    def report(self, progress: Any) -> None:
        """The engine's progress callback: keep the latest, the thread writes it. The report
        is made whole before it is published: the thread may take it at any moment."""
        latest = {name: getattr(progress, name) for name in PROGRESS_FIELDS}
        latest["message"] = PHASE_MESSAGES.get(progress.phase)
        self._latest = latest

    def beat(self) -> None:
        latest, self._latest = self._latest, None
        try:
            ours, cancelled = self.channel.heartbeat(latest)
        except Exception as exc:  # noqa: BLE001 - a full disk, a locked database, no server
            log.warning("job %s: heartbeat not recorded: %s", self.task.job_id, exc)
            return
        if not ours:
            self._stop_within(self.task.cancel_grace_s if cancelled else self.task.stop_grace_s)
        if self.task.parent_pid is not None and os.getppid() != self.task.parent_pid:
            self._stop_within(self.task.stop_grace_s)

    def _stop_within(self, grace_s: float) -> None:
        self.stop.set()
        deadline = time.monotonic() + grace_s
        self._deadline = deadline if self._deadline is None else min(self._deadline, deadline)

    def run(self) -> None:
        """Beat every ``beat_s``; once told to stop, look at the deadline every 0.1 s, the
        first time right after the beat that told it (before: 0.1 s later, after a 0.5 s
        grace even for a cancelled job, so a cancel took up to 1.1 s and 1.53 s under load)."""
        while not self._done.wait(min(self.task.beat_s, 0.1) if self._deadline else
                                  self.task.beat_s):
            if self._deadline is None or time.monotonic() < self._deadline:
                self.beat()
            if self._deadline is not None and time.monotonic() >= self._deadline:
                if _own_process(self.task, main=False):
                    log.warning("job %s: the run did not stop in time; leaving now",
                                self.task.job_id)
                    os._exit(3)

    def close(self) -> None:
        self._done.set()
        self.join()
        self.beat()


def _own_process(task: WorkerTask, main: bool = True) -> bool:
    """Whether this attempt runs in a worker process of its own (a local worker), and, with
    ``main``, on that process's main thread."""
    if task.parent_pid is None:
        return False
    return not main or threading.current_thread() is threading.main_thread()


def worker_environment(task: WorkerTask) -> dict[str, str]:
    """What a worker process of its own sets before the engine loads: its Numba threads, and
    for a GPU job the one GPU it may see."""
    env = {"NUMBA_NUM_THREADS": str(task.threads)}
    if task.gpu is not None:
        env["CUDA_VISIBLE_DEVICES"] = str(task.gpu)
    return env


def _import_engine(task: WorkerTask) -> Any:
    if _own_process(task):
        os.environ.update(worker_environment(task))
    import numba

    from pipebed import engine
    numba.set_num_threads(max(1, min(task.threads, numba.config.NUMBA_NUM_THREADS)))
    return engine


def run_job(task: WorkerTask) -> str:
    """Run one attempt; returns ``successful``, ``failed`` or ``stopped`` (to be resumed)."""
    stop = threading.Event()
    if _own_process(task):
        # The server coordinates shutdown; SIGTERM here means "checkpoint and leave".
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
    channel = task.channel()
    files = JobFiles(storage.location(task.job_dir))

    def still_ours() -> bool:
        # An older attempt may still be writing its checkpoint: wait while the job is ours.
        try:
            ours, _ = channel.heartbeat(None)
        except Exception as exc:  # noqa: BLE001 - the server may be restarting: keep waiting
            log.warning("job %s: heartbeat not recorded: %s", task.job_id, exc)
            ours = True
        return ours and not stop.is_set()

    with exclusive(files.lock, keep_trying=still_ours, pause=task.beat_s) as locked:
        if not locked:
            return "stopped"
        return _run_locked(task, channel, files, stop)


def _run_locked(task: WorkerTask, channel: Channel, files: JobFiles, stop: threading.Event
                ) -> str:
    scene_json = channel.start(task.report_s)
    if scene_json is None:
        return "stopped"
    monitor = Monitor(channel, task, stop)
    monitor.start()
    engine = None
    try:
        engine = _import_engine(task)
        scene = engine.Scene.model_validate_json(scene_json)
        resume = engine.store.has_checkpoint(files.store)  # else the run starts over
        options = {}
        if task.checkpoint_interval is not None:
            options["checkpoint_interval"] = task.checkpoint_interval
        summary = engine.run(
            scene,
            files.store,
            resume=resume,
            overwrite=not resume,
            progress=monitor.report,
            should_stop=stop.is_set,
            **options,
        )
    except Exception as exc:
        monitor.close()
        if engine is not None and isinstance(exc, engine.Cancelled):
            return "stopped"
        _record_failure(task, channel, files, exc)
        return "failed"
    monitor.close()
    channel.finish("succeed", {"summary": summary}, task.report_s)
    return "successful"


def _record_failure(task: WorkerTask, channel: Channel, files: JobFiles, exc: Exception) -> None:
    """The job's final status first, then its traceback (which a full disk may refuse). On a
    full disk the server frees its data directory's reserve so that the status can be written."""
    full = disk_full(exc)
    message = f"{type(exc).__name__}: {exc}"
    if full:
        message = f"the result directory is full ({exc}); free space and resubmit"
    channel.finish("fail", {"message": message, "disk_full": full}, task.report_s)
    try:
        files.log.write_text(traceback.format_exc())
    except OSError:
        log.warning("job %s failed and its log could not be written: %s", task.job_id, message)
