"""Dependencies shared by the routers: settings, job database, token, the job in the path, and
the job as the API shows it."""

from __future__ import annotations

import secrets
from typing import Annotated

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from pipebed.server.config import Settings
from pipebed.server.db.jobstore import JobStore
from pipebed.server.db.records import JobRecord
from pipebed.server.models import JobPublic


async def get_settings(request: Request) -> Settings:
    return request.app.state.settings


async def get_store(request: Request) -> JobStore:
    return request.app.state.store


SettingsDep = Annotated[Settings, Depends(get_settings)]
StoreDep = Annotated[JobStore, Depends(get_store)]


def base_url(request: Request) -> str:
    """The base of every link and ``Location`` the server writes: ``public_url`` when set,
    else the request's own (its Host header has passed the allowed_hosts check)."""
    configured = request.app.state.settings.public_url
    return (configured or str(request.base_url)).rstrip("/") + "/"


def public_job(request: Request, job: JobRecord) -> JobPublic:
    """A job as the API shows it, its links under ``base_url``."""
    return JobPublic.from_record(job, base_url(request), viewer=request.app.state.viewers.available)

_bearer = HTTPBearer(auto_error=False, description="the server's --token")


async def require_token(
    settings: SettingsDep,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> None:
    if settings.token is None:
        return
    expected = settings.token.get_secret_value().encode()
    given = b"" if credentials is None else credentials.credentials.encode()
    if not secrets.compare_digest(given, expected):
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "a valid bearer token is required",
            headers={"WWW-Authenticate": "Bearer"},
        )


async def get_job(job_id: str, store: StoreDep) -> JobRecord:
    # A primary-key read of a WAL database does not wait on writers: cheaper inline than
    # through the thread pool, which matters under many pollers.
    job = store.get(job_id)
    if job is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no job {job_id!r}")
    return job


JobDep = Annotated[JobRecord, Depends(get_job)]
