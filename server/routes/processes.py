"""OGC API - Processes, Part 1: Core, over the same jobs as ``/jobs``.

One process, ``pipebed-simulation``: its one input is a scene (the scene model's JSON schema),
its outputs the job's summary statistics and its zarr store. Execution is asynchronous only:
``POST /processes/pipebed-simulation/execution`` with ``{"inputs": {"scene": {...}}}`` answers
201, ``Location: /jobs/{jobID}`` and the job's status info; ``/jobs/{jobID}`` and
``/jobs/{jobID}/results`` are the routes of ``server.routes.jobs``.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Depends, HTTPException, Request, Response, status
from fastapi.concurrency import run_in_threadpool

from pipebed.engine import Scene
from pipebed.engine.scene import parse_text
from pipebed.server.deps import SettingsDep, StoreDep, base_url, public_job, require_token
from pipebed.server.models import PROCESS_ID, JobPublic
from pipebed.server.submission import Submitted, admit, rejected, validated_scene

CONFORMANCE = [
    "http://www.opengis.net/spec/ogcapi-processes-1/1.0/conf/core",
    "http://www.opengis.net/spec/ogcapi-processes-1/1.0/conf/ogc-process-description",
    "http://www.opengis.net/spec/ogcapi-processes-1/1.0/conf/json",
    "http://www.opengis.net/spec/ogcapi-processes-1/1.0/conf/job-list",
    "http://www.opengis.net/spec/ogcapi-processes-1/1.0/conf/oas30",
]
REL = "http://www.opengis.net/def/rel/ogc/1.0"

router = APIRouter(tags=["processes"])
protected = APIRouter(tags=["processes"], dependencies=[Depends(require_token)])


@router.get("/conformance")
def conformance() -> dict[str, list[str]]:
    """The conformance classes of OGC API - Processes this server implements."""
    return {"conformsTo": CONFORMANCE}


def _summary(base: str) -> dict[str, Any]:
    href = f"{base}processes/{PROCESS_ID}"
    return {
        "id": PROCESS_ID,
        "title": "particle-resolved pipe or box flow with settling spheres",
        "description": "Runs one scene (docs/method.md): the fluid, the pipe wall, the spheres and "
        "their contacts, into a zarr store; the summary statistics are its results.",
        "version": "1.0.0",
        "jobControlOptions": ["async-execute"],
        "outputTransmission": ["value", "reference"],
        "links": [
            {"href": href, "rel": "self", "type": "application/json", "title": "description"},
            {"href": f"{href}/execution", "rel": f"{REL}/execute", "title": "run a scene"},
        ],
    }


@protected.get("/processes")
def list_processes(request: Request) -> dict[str, Any]:
    """The processes: one, the simulation."""
    base = base_url(request)
    return {
        "processes": [_summary(base)],
        "links": [{"href": f"{base}processes", "rel": "self", "type": "application/json"}],
    }


def _no_such_process(process_id: str) -> HTTPException:
    return HTTPException(
        status.HTTP_404_NOT_FOUND,
        f"no process {process_id!r}; this server runs {PROCESS_ID!r}",
    )


@protected.get("/processes/{process_id}")
def describe_process(process_id: str, request: Request) -> dict[str, Any]:
    """The process description: its input is a scene (the scene model's JSON schema)."""
    if process_id != PROCESS_ID:
        raise _no_such_process(process_id)
    return {
        **_summary(base_url(request)),
        "inputs": {
            "scene": {
                "title": "scene",
                "description": "a scene document (docs/conventions.md), as a JSON object, or "
                "as TOML text in a qualified value with mediaType application/toml",
                "minOccurs": 1,
                "maxOccurs": 1,
                "schema": Scene.model_json_schema(),
            }
        },
        "outputs": {
            "summary": {
                "title": "summary statistics",
                "description": "time averages over the scene's averaging window",
                "schema": {"type": "object", "contentMediaType": "application/json"},
            },
            "store": {
                "title": "result store",
                "description": "the zarr store, for xarray.open_zarr (a reference)",
                "schema": {"type": "string", "format": "uri"},
            },
        },
    }


def _scene_input(body: Any) -> Any:
    """The scene of an execute request: an object, TOML text, or a qualified value of either."""
    inputs = body.get("inputs") if isinstance(body, dict) else None
    if not isinstance(inputs, dict) or "scene" not in inputs:
        raise rejected(("inputs", "scene"), 'an execute request is {"inputs": {"scene": ...}}',
                        "parse")
    scene = inputs["scene"]
    if isinstance(scene, dict) and "value" in scene:
        media = scene.get("mediaType", "application/json")
        scene = scene["value"]
        if media in ("application/toml", "text/toml") and isinstance(scene, str):
            return _toml(scene)
    if isinstance(scene, str):
        return _toml(scene)
    return scene


def _toml(text: str) -> Any:
    try:
        return parse_text(text, "toml")
    except ValueError as exc:
        raise rejected((), f"unreadable scene: {exc}", "parse", ("inputs", "scene")) from exc


def _execute_request(raw: bytes, content_type: str) -> Submitted:
    media = content_type.split(";")[0].strip().lower()
    if media != "application/json" and not media.endswith("+json"):
        raise HTTPException(
            status.HTTP_415_UNSUPPORTED_MEDIA_TYPE,
            f"send the execute request as application/json, not {media or 'untyped'!r}",
        )
    try:
        body = parse_text(raw.decode("utf-8"), "json")
    except (UnicodeDecodeError, ValueError) as exc:
        raise rejected((), f"unreadable execute request: {exc}", "parse") from exc
    return validated_scene(_scene_input(body), ("inputs", "scene"))


async def execute_request(request: Request) -> Submitted:
    raw = await request.body()
    return await run_in_threadpool(_execute_request, raw, request.headers.get("content-type", ""))


EXECUTE_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "application/json": {
                "schema": {
                    "type": "object",
                    "required": ["inputs"],
                    "properties": {
                        "inputs": {
                            "type": "object",
                            "required": ["scene"],
                            "properties": {"scene": {"$ref": "#/components/schemas/Scene"}},
                        },
                        "response": {"type": "string", "enum": ["document", "raw"]},
                    },
                }
            }
        },
    }
}


@protected.post(
    "/processes/{process_id}/execution",
    status_code=status.HTTP_201_CREATED,
    openapi_extra=EXECUTE_BODY,
    responses={404: {"description": "no such process"}, 429: {"description": "queue full"}},
)
def execute(
    process_id: str,
    submitted: Annotated[Submitted, Depends(execute_request)],
    request: Request,
    response: Response,
    settings: SettingsDep,
    store: StoreDep,
) -> JobPublic:
    """Run a scene as a job (asynchronously): 201, ``Location`` of the job's status."""
    if process_id != PROCESS_ID:
        raise _no_such_process(process_id)
    job = admit(submitted, settings, store)
    response.headers["Location"] = f"{base_url(request)}jobs/{job.id}"
    response.headers["Preference-Applied"] = "respond-async"
    return public_job(request, job)
