"""The job server: app factory, lifespan (scheduler and executor) and ``serve``."""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import uvicorn
from fastapi import Depends, FastAPI
from fastapi.concurrency import run_in_threadpool
from starlette.middleware.trustedhost import TrustedHostMiddleware

from pipebed.server.config import Settings
from pipebed.server.db.jobstore import JobStore
from pipebed.server.deps import require_token
from pipebed.server.files import DataDirLock
from pipebed.server.routes import health, internal, jobs, processes, root, view
from pipebed.server.runner.attempts import AttemptService, load_key
from pipebed.server.runner.executors import DaskExecutor, Executor, LocalExecutor
from pipebed.server.runner.scheduler import Scheduler
from pipebed.server.submission import scene_schemas
from pipebed.server.views import Viewers

log = logging.getLogger("pipebed.server")


def make_executor(settings: Settings) -> Executor:
    if settings.dask:
        return DaskExecutor(settings.workers, settings.dask, gpus=settings.gpu_count)
    return LocalExecutor(settings.workers, settings.gpu_count)


@asynccontextmanager
async def lifespan(app: FastAPI) -> AsyncIterator[None]:
    settings: Settings = app.state.settings
    lock = DataDirLock(settings.data_dir)
    lock.acquire()
    scheduler = Scheduler(
        app.state.store,
        app.state.executor,
        settings.data_dir,
        results_dir=settings.results_dir,
        attempt_key=app.state.attempt_key,
        server_url=settings.internal_url,
        threads=settings.threads,
        checkpoint_interval=settings.checkpoint_interval,
        max_restarts=settings.max_restarts,
        poll_s=settings.poll_s,
        shutdown_s=settings.shutdown_s,
        heartbeat_timeout_s=settings.heartbeat_timeout_s,
        retention_s=settings.retention_s,
        max_history=settings.max_history,
    )
    await run_in_threadpool(scheduler.start)
    try:
        yield
    finally:
        await run_in_threadpool(app.state.viewers.close)
        await run_in_threadpool(scheduler.stop)
        lock.release()


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    protected = settings.token is not None
    app = FastAPI(
        title="pipebed job service",
        summary="Particle-resolved simulations of liquid and spheres in a pipe, as jobs.",
        lifespan=lifespan,
        max_body_size=settings.max_body_bytes,
        # With a token, the schema is served behind it and the browser docs are off.
        openapi_url=None if protected else "/openapi.json",
        docs_url=None if protected else "/docs",
        redoc_url=None,
    )
    app.add_middleware(TrustedHostMiddleware, allowed_hosts=settings.hosts)
    app.state.settings = settings
    app.state.store = JobStore(settings.database_path)
    app.state.attempt_key = load_key(settings.data_dir)
    app.state.attempts = AttemptService(app.state.store, settings.data_dir)
    app.state.executor = make_executor(settings)
    app.state.viewers = Viewers(settings.max_viewers, settings.viewer_idle_s)
    app.include_router(root.router)
    app.include_router(health.router)
    app.include_router(jobs.router)
    app.include_router(processes.router)
    app.include_router(processes.protected)
    app.include_router(view.router)
    app.include_router(internal.router)
    _with_scene_schema(app)
    if protected:

        @app.get("/openapi.json", include_in_schema=False, dependencies=[Depends(require_token)])
        def openapi() -> dict[str, Any]:
            return app.openapi()

    return app


def _with_scene_schema(app: FastAPI) -> None:
    """Put the scene model into the OpenAPI components (``POST /jobs`` reads the body itself,
    because it takes TOML as well as JSON)."""
    generate = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            schema = generate()
            schema.setdefault("components", {}).setdefault("schemas", {}).update(
                scene_schemas()
            )
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]


def banner(settings: Settings, viewer: bool) -> str:
    """What ``pipebed serve`` prints at start: where the docs, the jobs and the viewer are."""
    everywhere = settings.host in ("0.0.0.0", "::", "")
    host = "localhost" if everywhere else settings.host
    host = f"[{host}]" if ":" in host else host
    base = f"http://{host}:{settings.port}"
    protected = settings.token is not None
    bearer = "  (send the header Authorization: Bearer TOKEN)" if protected else ""
    lines = [
        f"pipebed job service at {base}"
        + (f" (listening on every interface, {settings.host})" if everywhere else ""),
        f"  landing page   {base}/",
        f"  API docs       {base}/docs"
        if not protected
        else f"  API schema     {base}/openapi.json{bearer}",
        f"  jobs           {base}/jobs{bearer}",
    ]
    if viewer:
        query = "?token=TOKEN" if protected else ""
        lines.append(f"  3D view        {base}/jobs/<job id>/view{query}  (open it in a browser)")
    token = ", token=TOKEN" if protected else ""
    lines.append(f"  from Python    from pipebed import Client; Client({base!r}{token})")
    lines.append(f"  data           {settings.data_dir.resolve()}")
    if settings.results_dir != settings.data_dir / "jobs":
        lines.append(f"  results        {settings.results_dir}")
    return "\n".join(lines)


def serve(
    host: str | None = None,
    port: int | None = None,
    data_dir: str | Path | None = None,
    workers: int | None = None,
    dask: str | None = None,
    token: str | None = None,
) -> None:
    """``pipebed serve``: run the server (arguments left ``None`` come from the environment)."""
    given = {
        "host": host,
        "port": port,
        "data_dir": data_dir,
        "workers": workers,
        "dask": dask,
        "token": token,
    }
    settings = Settings(**{k: v for k, v in given.items() if v is not None})
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    if settings.token is None and settings.host not in ("127.0.0.1", "localhost", "::1"):
        log.warning(
            "serving on %s without a token: anyone who reaches it can run jobs", settings.host
        )
    app = create_app(settings)
    print(banner(settings, app.state.viewers.available), flush=True)
    uvicorn.run(
        app,
        host=settings.host,
        port=settings.port,
        timeout_graceful_shutdown=5,
        timeout_keep_alive=30,
        log_level="info",
    )
