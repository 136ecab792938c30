"""The public shapes of the job API. A job is created from a scene (``engine.Scene``, the create
model) and shown as ``JobPublic``; ``server.db.records.JobRecord`` is the internal row."""

from __future__ import annotations

from datetime import UTC, datetime

from pydantic import BaseModel, Field

from pipebed.server.db.records import JobRecord, JobStatus


class Link(BaseModel):
    href: str
    rel: str
    type: str | None = None
    title: str | None = None


def _when(ts: float | None) -> datetime | None:
    return None if ts is None else datetime.fromtimestamp(ts, UTC)


PROCESS_ID = "pipebed-simulation"
"""The one OGC API - Processes process of this service: run a scene."""


class JobPublic(BaseModel):
    """A job's status, as in OGC API - Processes ``statusInfo`` plus the simulation's progress."""

    id: str
    jobID: str = Field(description="OGC API - Processes: the job's id (the same as id)")
    processID: str = PROCESS_ID
    type: str = Field("process", description="OGC API - Processes: the kind of job")
    name: str
    status: JobStatus
    message: str = Field(description="what happened last; the error when failed")
    progress: int = Field(ge=0, le=100, description="percent of the estimated steps")
    step: int
    n_steps: int = Field(description="estimated number of time steps")
    time: float = Field(description="simulated time, s")
    t_star: float = Field(description="simulated time in bulk time units t U_b / D")
    wall_s: float = Field(description="wall-clock seconds of the current attempt")
    eta_s: float | None = Field(description="estimated wall-clock seconds left")
    n_cells: int
    restarts: int = Field(description="times the job was resumed after its worker died")
    created: datetime
    started: datetime | None
    finished: datetime | None
    updated: datetime
    heartbeat: datetime | None = Field(description="the worker's last sign of life")
    links: list[Link]

    @classmethod
    def from_record(cls, job: JobRecord, base_url: str, *, viewer: bool) -> JobPublic:
        href = f"{base_url.rstrip('/')}/jobs/{job.id}"
        links = [
            Link(href=href, rel="self", type="application/json", title="job status"),
            Link(
                href=f"{href}/results",
                rel="results",
                type="application/json",
                title="summary statistics (404 until successful)",
            ),
            Link(href=f"{href}/store", rel="store", title="zarr store, for xarray.open_zarr"),
            Link(
                href=f"{href}/events", rel="events", type="text/event-stream", title="live progress"
            ),
        ]
        if viewer:
            links.append(Link(href=f"{href}/view", rel="view", type="text/html", title="3D view"))
        return cls(
            id=job.id,
            jobID=job.id,
            name=job.name,
            status=job.status,
            message=job.message,
            progress=min(100, max(0, int(100 * job.fraction))),
            step=job.step,
            n_steps=job.n_steps,
            time=job.t,
            t_star=job.t_star,
            wall_s=job.wall_s,
            eta_s=job.eta_s,
            n_cells=job.n_cells,
            restarts=job.restarts,
            created=_when(job.created),
            started=_when(job.started),
            finished=_when(job.finished),
            updated=_when(job.updated),
            heartbeat=_when(job.heartbeat),
            links=links,
        )


class JobList(BaseModel):
    jobs: list[JobPublic]
    count: int = Field(description="jobs in this page")
    links: list[Link] = []


class Health(BaseModel):
    status: str = "ok"
    executor: str
    workers: int
