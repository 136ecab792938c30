"""The job's states and its record, one row of the jobs table.

States follow OGC API - Processes: ``accepted`` (queued), ``running``, ``successful``, ``failed``,
``dismissed``.
"""

from __future__ import annotations

import sqlite3
from dataclasses import dataclass
from enum import StrEnum


class JobStatus(StrEnum):
    accepted = "accepted"
    running = "running"
    successful = "successful"
    failed = "failed"
    dismissed = "dismissed"


FINISHED = (JobStatus.successful, JobStatus.failed, JobStatus.dismissed)


@dataclass(frozen=True)
class JobRecord:
    """One row of the jobs table (the server's internal view; see ``server.models``)."""

    id: str
    name: str
    status: JobStatus
    message: str
    scene: str
    n_cells: int
    n_steps: int
    created: float
    started: float | None
    finished: float | None
    updated: float
    step: int
    t: float
    t_star: float
    wall_s: float
    eta_s: float | None
    fraction: float
    attempt: int
    restarts: int
    worker_pid: int | None
    heartbeat: float | None
    summary: str | None
    purged: int
    device: str
    """``cpu`` or ``cuda`` (the scene's numerics.device): which of the executor's slots it takes."""

    @classmethod
    def from_row(cls, row: sqlite3.Row) -> JobRecord:
        data = dict(row)
        data["status"] = JobStatus(data["status"])
        return cls(**data)
