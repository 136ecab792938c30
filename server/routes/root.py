"""``GET /``: where things are. A browser (``Accept: text/html``) gets a page of links, a client
JSON links (OGC API landing-page style). No token: it lists addresses only."""

from __future__ import annotations

import html
from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import HTMLResponse, JSONResponse

from pipebed.server.config import Settings
from pipebed.server.deps import base_url

router = APIRouter(tags=["health"])


def service_links(base_url: str, settings: Settings, viewer: bool) -> list[dict[str, Any]]:
    """The service's addresses, the same for ``GET /`` and for ``pipebed serve``'s banner."""
    base = base_url.rstrip("/")
    protected = settings.token is not None
    links = [
        {"href": f"{base}/", "rel": "self", "type": "application/json", "title": "this document"},
    ]
    if not protected:
        links.append(
            {
                "href": f"{base}/docs",
                "rel": "service-doc",
                "type": "text/html",
                "title": "API docs (try the calls in the browser)",
            }
        )
    links += [
        {
            "href": f"{base}/openapi.json",
            "rel": "service-desc",
            "type": "application/vnd.oai.openapi+json;version=3.1",
            "title": "OpenAPI schema" + (" (send the token)" if protected else ""),
        },
        {
            "href": f"{base}/jobs",
            "rel": "jobs",
            "type": "application/json",
            "title": "the jobs, newest first; POST a scene here to run it"
            + (" (send the token)" if protected else ""),
        },
        {"href": f"{base}/health", "rel": "health", "type": "application/json", "title": "alive?"},
        {
            "href": f"{base}/conformance",
            "rel": "http://www.opengis.net/def/rel/ogc/1.0/conformance",
            "type": "application/json",
            "title": "OGC API - Processes conformance classes",
        },
        {
            "href": f"{base}/processes",
            "rel": "http://www.opengis.net/def/rel/ogc/1.0/processes",
            "type": "application/json",
            "title": "OGC API - Processes: the simulation as a process",
        },
        {
            "href": f"{base}/jobs",
            "rel": "http://www.opengis.net/def/rel/ogc/1.0/job-list",
            "type": "application/json",
            "title": "OGC API - Processes: the jobs",
        },
    ]
    if viewer:
        query = "?token=TOKEN" if protected else ""
        links.append(
            {
                "href": f"{base}/jobs/{{id}}/view{query}",
                "rel": "view",
                "type": "text/html",
                "title": "a job's 3D view: open it in a browser, with the job's id"
                + (" and the server's token" if protected else ""),
                "templated": True,
            }
        )
    return links


def _wants_html(request: Request) -> bool:
    accept = request.headers.get("accept", "")
    return "text/html" in accept and not accept.startswith("application/json")


@router.get(
    "/",
    responses={200: {"content": {"text/html": {}}, "description": "links to the service"}},
)
def landing(request: Request) -> Any:
    """Links to the API docs, the schema, the jobs, the health check and the 3D view."""
    settings: Settings = request.app.state.settings
    links = service_links(
        base_url(request), settings, viewer=request.app.state.viewers.available
    )
    if not _wants_html(request):
        return JSONResponse({"title": request.app.title, "links": links})
    items = "".join(
        (
            f"<code>{html.escape(link['href'])}</code>"
            if link.get("templated")
            else f'<a href="{html.escape(link["href"])}">{html.escape(link["href"])}</a>'
        ).join(("<li>", f" &mdash; {html.escape(link['title'])}</li>"))
        for link in links[1:]
    )
    base = base_url(request).rstrip("/")
    token = ", token=TOKEN" if settings.token is not None else ""
    page = (
        "<!doctype html><html><head><meta charset='utf-8'><title>pipebed</title></head>"
        "<body style='font-family:sans-serif;max-width:50em;margin:2em auto'>"
        f"<h1>{html.escape(request.app.title)}</h1><p>{html.escape(request.app.summary or '')}</p>"
        f"<ul>{items}</ul>"
        "<h2>From Python</h2>"
        f"<pre>from pipebed import Client\nc = Client({base!r}{token})\n"
        "job = c.submit('scenes/first.toml')\njob.wait()\nds = job.open()</pre>"
        "</body></html>"
    )
    return HTMLResponse(page)
