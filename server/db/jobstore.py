"""Job records in SQLite (WAL): the queue, the states and the progress of every job.

The database is the only shared state between the server, its scheduler thread and the workers
(local processes or Dask tasks), so a job survives the death of any of them. The states are those
of ``records.JobStatus``.

Ownership of a running job is fenced by ``attempt``: every claim increments it, and a worker only
writes while the row is still ``running`` with its own attempt. Re-queueing a job (server shutdown,
restart, a dead worker) or dismissing it therefore makes any older worker stop by itself.
"""

from __future__ import annotations

import json
import math
import sqlite3
import threading
import time
import uuid
from pathlib import Path
from typing import Any

from pipebed.server.db.records import FINISHED, JobRecord, JobStatus

_SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY,
    name TEXT NOT NULL,
    status TEXT NOT NULL,
    message TEXT NOT NULL DEFAULT '',
    scene TEXT NOT NULL,
    n_cells INTEGER NOT NULL,
    n_steps INTEGER NOT NULL,
    created REAL NOT NULL,
    started REAL,
    finished REAL,
    updated REAL NOT NULL,
    step INTEGER NOT NULL DEFAULT 0,
    t REAL NOT NULL DEFAULT 0,
    t_star REAL NOT NULL DEFAULT 0,
    wall_s REAL NOT NULL DEFAULT 0,
    eta_s REAL,
    fraction REAL NOT NULL DEFAULT 0,
    attempt INTEGER NOT NULL DEFAULT 0,
    restarts INTEGER NOT NULL DEFAULT 0,
    worker_pid INTEGER,
    heartbeat REAL,
    summary TEXT,
    purged INTEGER NOT NULL DEFAULT 0,
    device TEXT NOT NULL DEFAULT 'cpu'
);
CREATE INDEX IF NOT EXISTS jobs_status ON jobs (status, created);
"""


class JobStore:
    """Thread-safe access to the jobs database: one connection per thread, WAL journal."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._local = threading.local()
        with self._conn() as conn:
            conn.executescript(_SCHEMA)
            columns = {row["name"] for row in conn.execute("PRAGMA table_info(jobs)")}
            if "device" not in columns:  # a database from before GPU jobs: all ran on CPUs
                conn.execute("ALTER TABLE jobs ADD COLUMN device TEXT NOT NULL DEFAULT 'cpu'")

    def _conn(self) -> sqlite3.Connection:
        conn = getattr(self._local, "conn", None)
        if conn is None:
            conn = sqlite3.connect(self.path, timeout=30.0, isolation_level=None)
            conn.row_factory = sqlite3.Row
            conn.execute("PRAGMA journal_mode=WAL")
            conn.execute("PRAGMA synchronous=NORMAL")
            self._local.conn = conn
        return conn

    def _one(self, sql: str, args: tuple[Any, ...] = ()) -> JobRecord | None:
        row = self._conn().execute(sql, args).fetchone()
        return None if row is None else JobRecord.from_row(row)

    def _update(self, sql: str, args: tuple[Any, ...]) -> bool:
        return self._conn().execute(sql, args).rowcount > 0

    # -- the API side ---------------------------------------------------------------------------

    def create(
        self, name: str, scene_json: str, n_cells: int, n_steps: int, max_queued: int | None = None,
        device: str = "cpu",
    ) -> JobRecord | None:
        """A new accepted job to run on ``device`` (``cpu`` or ``cuda``); None when
        ``max_queued`` jobs already wait. The count and the insert are one write transaction,
        so concurrent submissions cannot overshoot."""
        now = time.time()
        job_id = uuid.uuid4().hex
        conn = self._conn()
        conn.execute("BEGIN IMMEDIATE")
        try:
            waiting = conn.execute(
                "SELECT COUNT(*) FROM jobs WHERE status = ?", (JobStatus.accepted,)
            ).fetchone()[0]
            if max_queued is not None and waiting >= max_queued:
                conn.execute("ROLLBACK")
                return None
            conn.execute(
                "INSERT INTO jobs (id, name, status, scene, n_cells, n_steps, created, updated,"
                " device) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (job_id, name, JobStatus.accepted, scene_json, n_cells, n_steps, now, now, device),
            )
            conn.execute("COMMIT")
        except BaseException:
            conn.execute("ROLLBACK")
            raise
        return self.get(job_id)

    def get(self, job_id: str) -> JobRecord | None:
        return self._one("SELECT * FROM jobs WHERE id = ?", (job_id,))

    def get_many(self, job_ids: list[str]) -> list[JobRecord]:
        """The jobs of ``job_ids`` that exist, in that order."""
        marks = ", ".join("?" * len(job_ids))
        rows = self._conn().execute(f"SELECT * FROM jobs WHERE id IN ({marks})", job_ids)
        found = {r["id"]: JobRecord.from_row(r) for r in rows.fetchall()}
        return [found[j] for j in job_ids if j in found]

    def list(
        self, statuses: list[JobStatus] | None = None, limit: int = 100, offset: int = 0
    ) -> list[JobRecord]:
        sql, args = "SELECT * FROM jobs", []
        if statuses:
            sql += f" WHERE status IN ({', '.join('?' * len(statuses))})"
            args += [str(s) for s in statuses]
        sql += " ORDER BY created DESC, id LIMIT ? OFFSET ?"
        rows = self._conn().execute(sql, (*args, limit, offset)).fetchall()
        return [JobRecord.from_row(r) for r in rows]

    def count(self, status: JobStatus) -> int:
        return (
            self._conn()
            .execute("SELECT COUNT(*) FROM jobs WHERE status = ?", (status,))
            .fetchone()[0]
        )

    def dismiss(self, job_id: str) -> JobRecord | None:
        """Cancel an accepted or running job, or dismiss a finished one."""
        now = time.time()
        self._update(
            "UPDATE jobs SET status = ?, finished = COALESCE(finished, ?), updated = ?,"
            " message = CASE status WHEN 'accepted' THEN 'cancelled before it started'"
            " WHEN 'running' THEN 'cancelled while running' ELSE 'dismissed' END"
            " WHERE id = ? AND status != ?",
            (JobStatus.dismissed, now, now, job_id, JobStatus.dismissed),
        )
        return self.get(job_id)

    # -- the scheduler side ---------------------------------------------------------------------

    def claim_next(self, device: str = "cpu") -> JobRecord | None:
        """Move the oldest accepted job for ``device`` to running under a new attempt number."""
        now = time.time()
        row = (
            self._conn()
            .execute(
                "UPDATE jobs SET status = ?, attempt = attempt + 1, updated = ?, heartbeat = ?,"
                " worker_pid = NULL, started = COALESCE(started, ?)"
                " WHERE id = (SELECT id FROM jobs WHERE status = ? AND device = ?"
                " ORDER BY created, id LIMIT 1) AND status = ? RETURNING *",
                (JobStatus.running, now, now, now, JobStatus.accepted, device, JobStatus.accepted),
            )
            .fetchone()
        )
        return None if row is None else JobRecord.from_row(row)

    def requeue(self, job_id: str, attempt: int, *, crashed: bool) -> bool:
        """Put a running job back in the queue (it resumes from its checkpoint)."""
        return self._update(
            "UPDATE jobs SET status = ?, updated = ?, worker_pid = NULL, restarts = restarts + ?"
            " WHERE id = ? AND attempt = ? AND status = ?",
            (JobStatus.accepted, time.time(), int(crashed), job_id, attempt, JobStatus.running),
        )

    def requeue_all_running(self) -> int:
        """At start-up: jobs left running by an earlier server go back to the queue."""
        return (
            self._conn()
            .execute(
                "UPDATE jobs SET status = ?, updated = ?, worker_pid = NULL WHERE status = ?",
                (JobStatus.accepted, time.time(), JobStatus.running),
            )
            .rowcount
        )

    def running(self) -> list[JobRecord]:
        """At start-up with an executor whose attempts outlive the server (Dask): the jobs it
        takes over, their heartbeat clock restarted so that their workers have time to reach
        the new server."""
        now = time.time()
        rows = (
            self._conn()
            .execute(
                "UPDATE jobs SET heartbeat = ? WHERE status = ? RETURNING *",
                (now, JobStatus.running),
            )
            .fetchall()
        )
        return [JobRecord.from_row(r) for r in rows]

    def stale(self, older_than: float) -> list[JobRecord]:
        """Running jobs whose worker has not beaten since ``older_than`` (a time.time())."""
        rows = (
            self._conn()
            .execute(
                "SELECT * FROM jobs WHERE status = ? AND heartbeat < ?",
                (JobStatus.running, older_than),
            )
            .fetchall()
        )
        return [JobRecord.from_row(r) for r in rows]

    def expired(self, before: float | None, keep: int) -> list[str]:
        """Finished jobs to forget: those that finished before ``before`` (a time.time()) and
        all but the ``keep`` most recently finished."""
        marks = ", ".join("?" * len(FINISHED))
        rows = (
            self._conn()
            .execute(
                f"SELECT id FROM jobs WHERE status IN ({marks}) AND finished < ?"
                f" UNION SELECT id FROM (SELECT id FROM jobs WHERE status IN ({marks})"
                " ORDER BY finished DESC, id LIMIT -1 OFFSET ?)",
                (*FINISHED, -math.inf if before is None else before, *FINISHED, keep),
            )
            .fetchall()
        )
        return [r[0] for r in rows]

    def delete(self, job_id: str) -> None:
        self._update("DELETE FROM jobs WHERE id = ?", (job_id,))

    def to_purge(self) -> list[str]:
        rows = (
            self._conn()
            .execute("SELECT id FROM jobs WHERE status = ? AND purged = 0", (JobStatus.dismissed,))
            .fetchall()
        )
        return [r[0] for r in rows]

    def mark_purged(self, job_id: str) -> None:
        self._update("UPDATE jobs SET purged = 1 WHERE id = ?", (job_id,))

    # -- the worker side (every write is fenced by the attempt) ---------------------------------

    def start_attempt(self, job_id: str, attempt: int, pid: int) -> JobRecord | None:
        """The worker's claim of its attempt: once only, so that a second run of one attempt
        (a Dask task run again after its worker vanished) leaves it to the scheduler to
        re-queue the job under a new attempt, instead of two runs sharing one attempt."""
        now = time.time()
        claimed = self._update(
            "UPDATE jobs SET worker_pid = ?, heartbeat = ?, updated = ?"
            " WHERE id = ? AND attempt = ? AND status = ? AND worker_pid IS NULL",
            (pid, now, now, job_id, attempt, JobStatus.running),
        )
        return self.get(job_id) if claimed else None

    def heartbeat(self, job_id: str, attempt: int, progress: dict[str, Any] | None) -> bool:
        """Record liveness (and progress, with the message of its phase when it has one);
        False when this attempt no longer owns the job."""
        now = time.time()
        if progress is None:
            return self._update(
                "UPDATE jobs SET heartbeat = ? WHERE id = ? AND attempt = ? AND status = ?",
                (now, job_id, attempt, JobStatus.running),
            )
        return self._update(
            "UPDATE jobs SET heartbeat = ?, updated = ?, step = ?, n_steps = ?, t = ?,"
            " t_star = ?, wall_s = ?, eta_s = ?, fraction = ?, message = COALESCE(?, message)"
            " WHERE id = ? AND attempt = ? AND status = ?",
            (
                now,
                now,
                int(progress["step"]),
                int(progress["n_steps"]),
                float(progress["t"]),
                float(progress["t_star"]),
                float(progress["wall_s"]),
                progress["eta_s"],
                float(progress["fraction"]),
                progress.get("message"),
                job_id,
                attempt,
                JobStatus.running,
            ),
        )

    def succeed(self, job_id: str, attempt: int, summary: dict[str, Any]) -> bool:
        now = time.time()
        return self._update(
            "UPDATE jobs SET status = ?, summary = ?, fraction = 1, eta_s = 0,"
            " finished = ?, updated = ?, message = 'finished', worker_pid = NULL"
            " WHERE id = ? AND attempt = ? AND status = ?",
            (
                JobStatus.successful,
                json.dumps(summary),
                now,
                now,
                job_id,
                attempt,
                JobStatus.running,
            ),
        )

    def fail(self, job_id: str, message: str, attempt: int) -> bool:
        now = time.time()
        return self._update(
            "UPDATE jobs SET status = ?, message = ?, finished = ?, updated = ?,"
            " worker_pid = NULL WHERE id = ? AND attempt = ? AND status = ?",
            (JobStatus.failed, message, now, now, job_id, attempt, JobStatus.running),
        )
