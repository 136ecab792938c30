"""``POST /internal/attempts/{job_id}/{attempt}/{operation}``: the attempt protocol over HTTP.

Workers on other hosts (Dask) claim, beat and finish their attempt here instead of opening the
job database (``server/runner/attempts.py``). Each attempt authenticates with its own secret as
a bearer token, not with the server's token: a worker holds the right to its own attempt only.
"""

from __future__ import annotations

import hmac
from typing import Annotated, Any

from fastapi import APIRouter, Body, Header, HTTPException, Request, status
from fastapi.concurrency import run_in_threadpool

from pipebed.server.runner.attempts import OPERATIONS, AttemptService, attempt_secret

router = APIRouter(prefix="/internal/attempts", tags=["internal"], include_in_schema=False)


@router.post("/{job_id}/{attempt}/{operation}")
async def attempt_operation(
    job_id: str,
    attempt: int,
    operation: str,
    request: Request,
    body: Annotated[dict[str, Any], Body()],
    authorization: Annotated[str, Header()] = "",
) -> dict[str, Any]:
    expected = attempt_secret(request.app.state.attempt_key, job_id, attempt)
    given = authorization.removeprefix("Bearer ").strip()
    if not hmac.compare_digest(given.encode(), expected.encode()):
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "not this attempt's secret")
    if operation not in OPERATIONS:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no operation {operation!r}")
    if request.app.state.store.get(job_id) is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no job {job_id!r}")
    service: AttemptService = request.app.state.attempts
    try:
        return await run_in_threadpool(service.handle, job_id, attempt, operation, body)
    except (KeyError, TypeError, ValueError) as exc:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_ENTITY, str(exc)) from exc
