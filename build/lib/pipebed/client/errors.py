"""Typed errors for the server's 4xx answers and for jobs that did not succeed."""

from __future__ import annotations

from typing import Any

import httpx


class PipebedError(Exception):
    """An answer of the server that is not a success."""

    def __init__(self, message: str, status_code: int | None = None, detail: Any = None) -> None:
        super().__init__(message)
        self.status_code = status_code
        self.detail = detail


class SceneRejected(PipebedError):
    """422: the scene is invalid or over the server's limits; ``paths`` names the keys."""

    @property
    def errors(self) -> list[dict[str, Any]]:
        return self.detail if isinstance(self.detail, list) else []

    @property
    def paths(self) -> list[str]:
        return [
            err.get("path") or ".".join(str(p) for p in err.get("loc", [])[1:])
            for err in self.errors
        ]


class InvalidRequest(PipebedError, ValueError):
    """422 for anything but the scene: a query parameter (``status``, ``limit``) out of range."""


class ServerUnavailable(PipebedError, ConnectionError):
    """No server answers at the client's URL (refused, unreachable or timed out)."""

    def __init__(self, url: str, reason: object) -> None:
        port = url.rsplit(":", 1)[-1].split("/")[0]
        hint = f" --port {port}" if port.isdigit() and port != "8000" else ""
        super().__init__(
            f"no pipebed server answers at {url} ({reason}).\n"
            f"  Start one with `pipebed serve{hint}` (or `bash scripts/serve.sh`), or give the"
            " address of a running one: Client(url=..., token=...)."
        )
        self.url = url


class Unauthorized(PipebedError):
    """401: no token or a wrong one."""


class NotFound(PipebedError):
    """404: no such job, no results yet, or no such key in the store."""


class QueueFull(PipebedError):
    """429: too many jobs are waiting; ``retry_after`` seconds is the server's advice."""

    def __init__(self, message: str, status_code: int, detail: Any, retry_after: float) -> None:
        super().__init__(message, status_code, detail)
        self.retry_after = retry_after


class JobFailed(PipebedError):
    """The job ended ``failed`` or ``dismissed``; ``status`` says which, the message why."""

    def __init__(self, job_id: str, status: str, message: str) -> None:
        super().__init__(f"job {job_id} {status}: {message}")
        self.job_id, self.status = job_id, status


MAX_DETAIL_CHARS = 2000
"""An error body that is not the server's JSON (a proxy's page, say) is quoted up to this."""


def _detail(response: httpx.Response) -> Any:
    """The ``detail`` of an error answer, whatever shape the body has."""
    try:
        body = response.json()
    except ValueError:
        return response.text[:MAX_DETAIL_CHARS]
    return body.get("detail", body) if isinstance(body, dict) else body


def _loc(error: dict[str, Any]) -> list[Any]:
    loc = error.get("loc")
    return list(loc) if isinstance(loc, list | tuple) else []


def _retry_after(response: httpx.Response) -> float:
    try:
        return float(response.headers.get("retry-after", 30))
    except ValueError:  # an HTTP date, or garbage
        return 30.0


def raise_for(response: httpx.Response) -> None:
    """The client's exception for an error answer; any body, JSON or not, gives one."""
    if response.is_success:
        return
    detail = _detail(response)
    code = response.status_code
    errors = [e for e in detail if isinstance(e, dict)] if isinstance(detail, list) else []
    if code == 422 and all((_loc(err) or ["body"])[0] == "body" for err in errors):
        lines = [f"{err.get('path') or '(scene)'}: {err.get('msg')}" for err in errors]
        raise SceneRejected("scene rejected:\n  " + "\n  ".join(lines), code, detail)
    if code == 422:
        lines = [
            f"{'.'.join(str(p) for p in _loc(err)[1:])}: {err.get('msg')}"
            for err in errors
        ]
        raise InvalidRequest(
            f"{response.request.method} {response.request.url.path} refused:\n  "
            + "\n  ".join(lines),
            code,
            detail,
        )
    text = f"{code} {response.request.method} {response.request.url}: {detail}"
    if code == 401:
        raise Unauthorized(text, code, detail)
    if code == 404:
        raise NotFound(text, code, detail)
    if code == 429:
        raise QueueFull(text, code, detail, _retry_after(response))
    raise PipebedError(text, code, detail)
