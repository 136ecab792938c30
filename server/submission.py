"""What a submitted scene goes through before it is queued: parsed (JSON or TOML), validated
into a scene with its derived numbers (422 naming the scene's key paths), checked against the
server's limits (422, 507) and the queue's length (429), then stored as an accepted job. Both
``POST /jobs`` and the OGC execute route submit this way."""

from __future__ import annotations

import json
import math
import sqlite3
from dataclasses import dataclass
from typing import Any

from fastapi import HTTPException, status
from fastapi.exceptions import RequestValidationError
from pydantic import ValidationError

from pipebed.engine import Scene
from pipebed.engine.derived import Derived
from pipebed.engine.scene import THIS_HOST, parse_text
from pipebed.server import limits
from pipebed.server.config import Settings
from pipebed.server.db.jobstore import JobStore
from pipebed.server.db.records import JobRecord
from pipebed.server.files import disk_full

TOML_TYPES = ("application/toml", "text/toml")


def scene_schemas() -> dict[str, Any]:
    """The scene's JSON schema as OpenAPI components (``Scene`` and its parts)."""
    schema = Scene.model_json_schema(ref_template="#/components/schemas/{model}")
    parts = schema.pop("$defs", {})
    return {**parts, "Scene": schema}


@dataclass(frozen=True)
class Submitted:
    """A valid submission: the scene data as sent, the scene and its derived numbers."""

    data: dict[str, Any]
    scene: Scene
    derived: Derived

    @property
    def n_cells(self) -> int:
        return self.derived.n_cells

    @property
    def n_steps(self) -> int:
        return int(math.ceil(self.derived.n_steps))


def _error(
    loc: tuple[Any, ...], msg: str, kind: str, within: tuple[Any, ...] = ()
) -> dict[str, Any]:
    """One 422 entry: ``loc`` in the request body (the scene sits at ``within``), ``path`` the
    scene's own key path."""
    return {
        "type": kind,
        "loc": ["body", *within, *loc],
        "path": ".".join(str(part) for part in loc),
        "msg": msg,
    }


def rejected(
    loc: tuple[Any, ...], msg: str, kind: str = "scene", within: tuple[Any, ...] = ()
) -> RequestValidationError:
    return RequestValidationError([_error(loc, msg, kind, within)])


DOMAIN_TAGS = ("pipe", "box", "periodic")


def _validation_errors(
    exc: ValidationError, within: tuple[Any, ...] = ()
) -> list[dict[str, Any]]:
    """pydantic's errors with scene key paths (the domain's union tag left out)."""
    return [
        _error(
            tuple(p for p in err["loc"] if p not in DOMAIN_TAGS), err["msg"], err["type"], within
        )
        for err in exc.errors(include_url=False)
    ]


def parse_body(raw: bytes, content_type: str) -> Any:
    """The body as scene data. The media type must be given: a body without one (which any web
    page may send across sites without a preflight) is refused, not read as JSON."""
    media = content_type.split(";")[0].strip().lower()
    if media in TOML_TYPES:
        fmt = "toml"
    elif media == "application/json" or media.endswith("+json"):
        fmt = "json"
    else:
        raise HTTPException(
            status.HTTP_415_UNSUPPORTED_MEDIA_TYPE,
            f"send the scene as application/json or application/toml, not {media or 'untyped'!r}",
        )
    try:
        return parse_text(raw.decode("utf-8"), fmt)
    except (UnicodeDecodeError, ValueError) as exc:  # TOMLDecodeError, JSONDecodeError
        raise rejected((), f"unreadable scene: {exc}", "parse") from exc


def validated_scene(data: Any, within: tuple[Any, ...] = ()) -> Submitted:
    """Scene data as a validated scene with its derived numbers, or 422 naming the key paths
    (the scene sits at ``within`` in the request body)."""
    if not isinstance(data, dict):
        raise rejected((), "a scene is a JSON object or a TOML document", within=within)
    try:
        # Whether a GPU is at hand is the executor's to say (its GPUs may be on Dask workers):
        # ``limits.exceeded`` refuses a cuda scene on a server without any.
        scene = Scene.model_validate(data, context={THIS_HOST: False})
        derived = scene.derived()
    except ValidationError as exc:
        raise RequestValidationError(_validation_errors(exc, within)) from exc
    except (ValueError, ArithmeticError, RecursionError) as exc:
        raise rejected((), f"the scene's numbers do not work out: {exc}", within=within) from exc
    return Submitted(data, scene, derived)


def admit(submitted: Submitted, settings: Settings, store: JobStore) -> JobRecord:
    """Queue a validated scene within the server's limits (422, 429, 507 otherwise)."""
    for excess in limits.exceeded(submitted.scene, submitted.derived, settings):
        raise rejected(excess.loc, excess.message, "limit")
    shortfall = limits.disk_shortfall(submitted.derived, settings)
    if shortfall:
        raise HTTPException(status.HTTP_507_INSUFFICIENT_STORAGE, shortfall)
    try:
        job = store.create(
            submitted.scene.name,
            json.dumps(submitted.data),
            submitted.n_cells,
            submitted.n_steps,
            max_queued=settings.max_queued,
            device=submitted.scene.numerics.device,
        )
    except sqlite3.OperationalError as exc:
        if not disk_full(exc):
            raise
        raise HTTPException(
            status.HTTP_507_INSUFFICIENT_STORAGE, f"the data directory is full: {exc}"
        ) from exc
    if job is None:
        raise HTTPException(
            status.HTTP_429_TOO_MANY_REQUESTS,
            f"{settings.max_queued} jobs are already waiting; try again later",
            headers={"Retry-After": "60"},
        )
    return job
