"""The job routes of the contract (``shared/interface.md`` section 4); what a submission goes
through before it is queued is ``server/submission.py``."""

from __future__ import annotations

import asyncio
import html
import json
from collections.abc import AsyncIterator
from typing import Annotated, Any

from fastapi import APIRouter, Depends, HTTPException, Query, Request, Response, status
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse, HTMLResponse
from fastapi.sse import EventSourceResponse, ServerSentEvent

from pipebed import storage
from pipebed.server.db.jobstore import JobStore
from pipebed.server.db.records import FINISHED, JobStatus
from pipebed.server.deps import (
    JobDep,
    SettingsDep,
    StoreDep,
    base_url,
    public_job,
    require_token,
)
from pipebed.server.files import JobFiles
from pipebed.server.models import JobList, JobPublic, Link
from pipebed.server.submission import Submitted, admit, parse_body, validated_scene

router = APIRouter(prefix="/jobs", tags=["jobs"], dependencies=[Depends(require_token)])

SCENE_BODY = {
    "requestBody": {
        "required": True,
        "description": "a scene document (shared/interface.md section 1), as JSON or TOML",
        "content": {
            "application/json": {"schema": {"$ref": "#/components/schemas/Scene"}},
            "application/toml": {"schema": {"type": "string"}},
        },
    }
}


def _validated(raw: bytes, content_type: str) -> Submitted:
    return validated_scene(parse_body(raw, content_type))


async def submitted_scene(request: Request) -> Submitted:
    """The request body as a validated scene, or 422 naming the key paths that are wrong.
    Validation runs in the thread pool, so a large scene does not hold up other requests."""
    raw = await request.body()
    return await run_in_threadpool(_validated, raw, request.headers.get("content-type", ""))


SubmittedDep = Annotated[Submitted, Depends(submitted_scene)]


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    openapi_extra=SCENE_BODY,
    responses={
        413: {"description": "request body too large"},
        415: {"description": "neither JSON nor TOML"},
        429: {"description": "the queue is full"},
    },
)
def create_job(
    submitted: SubmittedDep,
    request: Request,
    response: Response,
    settings: SettingsDep,
    store: StoreDep,
) -> JobPublic:
    """Queue a scene. Answers 201 with the job and its ``Location``."""
    job = admit(submitted, settings, store)
    response.headers["Location"] = f"{base_url(request)}jobs/{job.id}"
    return public_job(request, job)




@router.get("")
def list_jobs(
    request: Request,
    store: StoreDep,
    job_status: Annotated[list[JobStatus] | None, Query(alias="status")] = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    offset: Annotated[int, Query(ge=0, le=1_000_000_000)] = 0,
) -> JobList:
    """The jobs, newest first; ``?status=running&status=accepted`` filters."""
    jobs = [public_job(request, job) for job in store.list(job_status, limit, offset)]
    href = f"{base_url(request)}jobs"
    return JobList(jobs=jobs, count=len(jobs),
                   links=[Link(href=href, rel="self", type="application/json", title="the jobs")])


async def _follow(
    request: Request, store: JobStore, job_ids: list[str]
) -> AsyncIterator[ServerSentEvent]:
    """Each job (as ``GET /jobs/{id}``) each time it changes, until all have ended; the event
    name is the status. One database read per period for all of them."""
    poll_s = request.app.state.settings.poll_s
    last: dict[str, float] = {}
    while True:
        jobs = await run_in_threadpool(store.get_many, job_ids)
        for job in jobs:
            if last.get(job.id) != job.updated:
                last[job.id] = job.updated
                yield ServerSentEvent(
                    data=public_job(request, job).model_dump(mode="json"),
                    event=str(job.status),
                    id=f"{job.id}:{job.updated:.6f}",
                )
        if all(job.status in FINISHED for job in jobs) or await request.is_disconnected():
            return
        await asyncio.sleep(poll_s)


async def _known_jobs(
    store: StoreDep,
    job_ids: Annotated[list[str], Query(alias="id", min_length=1, max_length=1000)],
) -> list[str]:
    """The ``?id=`` jobs, each once; 404 naming the first that does not exist."""
    wanted = list(dict.fromkeys(job_ids))
    known = {job.id for job in await run_in_threadpool(store.get_many, wanted)}
    missing = [job_id for job_id in wanted if job_id not in known]
    if missing:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no job {missing[0]!r}")
    return wanted


@router.get(
    "/events",
    response_class=EventSourceResponse,
    responses={404: {"description": "no such job"}},
)
async def jobs_events(
    request: Request, store: StoreDep, job_ids: Annotated[list[str], Depends(_known_jobs)]
) -> AsyncIterator[ServerSentEvent]:
    """Server-sent events for several jobs at once (``?id=A&id=B``): each job each time it
    changes, until all have ended (a sweep follows its points on one connection)."""
    async for event in _follow(request, store, job_ids):
        yield event


@router.get("/{job_id}", responses={404: {"description": "no such job"}})
async def read_job(job: JobDep, request: Request) -> JobPublic:
    """Status, progress (0-100), step, simulated time, t*, wall time, ETA and links."""
    return public_job(request, job)


@router.delete("/{job_id}", responses={404: {"description": "no such job"}})
def dismiss_job(job: JobDep, request: Request, store: StoreDep) -> JobPublic:
    """Cancel a queued or running job (it stops within seconds), or dismiss a finished one.
    Either way the job's files are deleted; its record stays, ``dismissed``."""
    dismissed = store.dismiss(job.id)
    assert dismissed is not None
    request.app.state.viewers.close_job(job.id)
    return public_job(request, dismissed)


@router.get("/{job_id}/results", responses={404: {"description": "not (yet) successful"}})
async def read_results(job: JobDep) -> dict[str, Any]:
    """The run's summary statistics, once the job is ``successful``."""
    if job.status != JobStatus.successful or job.summary is None:
        raise HTTPException(
            status.HTTP_404_NOT_FOUND, f"job {job.id} is {job.status}; results come when successful"
        )
    return json.loads(job.summary)


def _listing(url_path: str, names: list[str]) -> HTMLResponse:
    """A folder as links, the way fsspec's HTTP file system lists a directory."""
    base = url_path.rstrip("/")
    items = "".join(
        f'<li><a href="{html.escape(f"{base}/{name}")}">{html.escape(name)}</a></li>'
        for name in names
    )
    return HTMLResponse(f"<!doctype html><ul>{items}</ul>")


@router.api_route(
    "/{job_id}/store/{key:path}",
    methods=["GET", "HEAD"],
    responses={403: {"description": "path leaves the store"}, 404: {"description": "no such key"}},
)
def read_store(job: JobDep, request: Request, settings: SettingsDep, key: str) -> Response:
    """The job's zarr store, read-only: ``xarray.open_zarr(".../jobs/ID/store")``.

    A missing key answers 404 (zarr reads that as absent); a folder answers a list of links.
    """
    root = JobFiles.at(settings.results_dir, job.id).store
    if job.status == JobStatus.dismissed or not root.is_dir():
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"job {job.id} has no store")
    if isinstance(root, storage.Location):
        return _remote_key(root, key, request.url.path)
    root = root.resolve()
    try:
        target = (root / key).resolve()
        is_file, is_dir = target.is_file(), target.is_dir()
    except (OSError, ValueError) as exc:
        raise HTTPException(status.HTTP_404_NOT_FOUND, "no such key") from exc
    if not target.is_relative_to(root):
        raise HTTPException(status.HTTP_403_FORBIDDEN, "the path leaves the store")
    if is_file:
        media = "application/json" if target.suffix == ".json" else "application/octet-stream"
        return FileResponse(target, media_type=media)
    if is_dir:
        return _listing(request.url.path, sorted(p.name for p in target.iterdir()))
    raise HTTPException(status.HTTP_404_NOT_FOUND, f"no key {key!r} in the store")


def _remote_key(root: storage.Location, key: str, url_path: str) -> Response:
    """A key of a store in object storage, answered as ``read_store`` answers a local one."""
    try:
        found = storage.read_key(root, key)
    except PermissionError as exc:
        raise HTTPException(status.HTTP_403_FORBIDDEN, "the path leaves the store") from exc
    if found is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no key {key!r} in the store")
    if isinstance(found, list):
        return _listing(url_path, found)
    media = "application/json" if key.endswith(".json") else "application/octet-stream"
    return Response(found, media_type=media)


@router.api_route("/{job_id}/store", methods=["GET", "HEAD"], include_in_schema=False)
def read_store_root(job: JobDep, request: Request, settings: SettingsDep) -> Response:
    return read_store(job, request, settings, "")


@router.get("/{job_id}/events", response_class=EventSourceResponse)
async def job_events(
    job: JobDep, request: Request, store: StoreDep
) -> AsyncIterator[ServerSentEvent]:
    """Server-sent events: the job (as ``GET /jobs/{id}``) each time it changes, until it ends.
    The event name is the status."""
    async for event in _follow(request, store, [job.id]):
        yield event
