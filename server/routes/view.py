"""``/jobs/{id}/view``: the job's 3D view through the API's port, behind its token.

A browser cannot send a bearer header, so the view also takes the token once as ``?token=``:
the answer sets it as an HttpOnly cookie for the view's path and redirects to the view without
it. The page (``/jobs/{id}/view/``) and its websocket (``/jobs/{id}/view``, where viser's page
connects) are proxied to the job's viewer, a viser server on 127.0.0.1 (``server.views``).
"""

from __future__ import annotations

import asyncio
import contextlib
import secrets
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import httpx
from fastapi import APIRouter, FastAPI, HTTPException, Query, Request, Response, WebSocket, status
from fastapi.responses import RedirectResponse

from pipebed.server.config import Settings
from pipebed.server.db.records import JobRecord, JobStatus
from pipebed.server.deps import StoreDep, get_job
from pipebed.server.files import JobFiles
from pipebed.server.views import Viewers

if TYPE_CHECKING:
    from websockets.asyncio.client import ClientConnection

router = APIRouter(prefix="/jobs", tags=["jobs"])
COOKIE = "pipebed_token"
PROXIED_HEADERS = ("content-type", "content-encoding", "cache-control")


def _token_ok(
    settings: Settings, header: str | None, cookie: str | None, query: str | None
) -> bool:
    if settings.token is None:
        return True
    expected = settings.token.get_secret_value().encode()
    given = [query, cookie]
    if header and header.lower().startswith("bearer "):
        given.append(header[7:])
    return any(g is not None and secrets.compare_digest(g.encode(), expected) for g in given)


def _unauthorized() -> HTTPException:
    return HTTPException(
        status.HTTP_401_UNAUTHORIZED,
        "a valid token is required: open the view as /jobs/ID/view?token=TOKEN",
        headers={"WWW-Authenticate": "Bearer"},
    )


def _viewable(app: FastAPI, job: JobRecord) -> tuple[Viewers, Path]:
    viewers: Viewers = app.state.viewers
    settings: Settings = app.state.settings
    if not viewers.available:
        raise HTTPException(status.HTTP_404_NOT_FOUND, "this server has no 3D viewer")
    store = JobFiles.at(settings.results_dir, job.id).store
    if job.status == JobStatus.dismissed or not store.is_dir():
        raise HTTPException(status.HTTP_409_CONFLICT, f"job {job.id} has no store to view yet")
    return viewers, store


@router.get(
    "/{job_id}/view",
    response_class=RedirectResponse,
    status_code=status.HTTP_307_TEMPORARY_REDIRECT,
    responses={
        401: {"description": "no token (as a header, ?token= or the view's cookie)"},
        404: {"description": "no such job, or no viewer on this server"},
        409: {"description": "no store"},
    },
)
async def open_view(
    job_id: str,
    request: Request,
    store_db: StoreDep,
    token: Annotated[str | None, Query(description="the server's token, for a browser")] = None,
) -> Response:
    """The job's 3D view, opened in a browser (a redirect to ``/jobs/{id}/view/``)."""
    settings: Settings = request.app.state.settings
    if not _token_ok(
        settings, request.headers.get("authorization"), request.cookies.get(COOKIE), token
    ):
        raise _unauthorized()
    job = await get_job(job_id, store_db)
    _viewable(request.app, job)
    answer = RedirectResponse(f"{request.url.path}/", status.HTTP_307_TEMPORARY_REDIRECT)
    if token is not None and settings.token is not None:
        answer.set_cookie(COOKIE, token, path=request.url.path, httponly=True, samesite="strict")
    return answer


@router.get("/{job_id}/view/{path:path}", include_in_schema=False)
async def view_page(job_id: str, path: str, request: Request, store_db: StoreDep) -> Response:
    settings: Settings = request.app.state.settings
    if not _token_ok(
        settings,
        request.headers.get("authorization"),
        request.cookies.get(COOKIE),
        request.query_params.get("token"),
    ):
        raise _unauthorized()
    job = await get_job(job_id, store_db)
    viewers, store = _viewable(request.app, job)
    try:
        view = await asyncio.to_thread(viewers.open, job.id, store)
    except FileNotFoundError as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from exc
    headers = {"accept-encoding": request.headers.get("accept-encoding", "identity")}
    async with (
        httpx.AsyncClient(timeout=30) as http,
        http.stream("GET", f"http://127.0.0.1:{view.port}/{path}", headers=headers) as upstream,
    ):
        body = b"".join([chunk async for chunk in upstream.aiter_raw()])  # still compressed
    return Response(
        body,
        upstream.status_code,
        headers={k: v for k, v in upstream.headers.items() if k.lower() in PROXIED_HEADERS},
    )


@router.websocket("/{job_id}/view")
@router.websocket("/{job_id}/view/")
async def view_socket(websocket: WebSocket, job_id: str) -> None:
    """viser's websocket, relayed to the job's viewer."""
    import websockets.asyncio.client

    app = websocket.app
    settings: Settings = app.state.settings
    if not _token_ok(
        settings,
        websocket.headers.get("authorization"),
        websocket.cookies.get(COOKIE),
        websocket.query_params.get("token"),
    ):
        await websocket.close(code=status.WS_1008_POLICY_VIOLATION, reason="token required")
        return
    job = app.state.store.get(job_id)
    try:
        if job is None:
            raise HTTPException(status.HTTP_404_NOT_FOUND, f"no job {job_id!r}")
        viewers, store = _viewable(app, job)
        view = await asyncio.to_thread(viewers.open, job.id, store)
    except (HTTPException, FileNotFoundError) as exc:
        await websocket.close(code=status.WS_1008_POLICY_VIOLATION, reason=str(exc)[:120])
        return
    offered = [p.strip() for p in websocket.headers.get("sec-websocket-protocol", "").split(",")]
    offered = [p for p in offered if p]
    async with websockets.asyncio.client.connect(
        f"ws://127.0.0.1:{view.port}",
        subprotocols=offered or None,  # type: ignore[arg-type]
        max_size=None,
        compression=None,
    ) as upstream:
        await websocket.accept(subprotocol=upstream.subprotocol)
        viewers.touch(view, connections=1)
        try:
            await _relay(websocket, upstream, lambda: viewers.touch(view))
        finally:
            viewers.touch(view, connections=-1)


async def _relay(
    websocket: WebSocket, upstream: ClientConnection, used: Callable[[], None]
) -> None:
    """Copy messages both ways until either side closes."""

    async def down() -> None:
        async for message in upstream:
            if isinstance(message, bytes):
                await websocket.send_bytes(message)
            else:
                await websocket.send_text(message)

    async def up() -> None:
        while True:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                return
            used()
            data = message.get("bytes")
            await upstream.send(data if data is not None else message.get("text", ""))

    tasks = [asyncio.create_task(down()), asyncio.create_task(up())]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        with contextlib.suppress(Exception):
            await websocket.close()
