"""The client against a mock transport: event parsing, retries and the sweep's one stream."""

from __future__ import annotations

import json

import httpx
import pytest

from pipebed.client import Client
from pipebed.client.errors import PipebedError


def client_with(handler) -> Client:
    c = Client("http://127.0.0.1:9", retry_for=2.0)
    c._http = httpx.Client(base_url=c.url, transport=httpx.MockTransport(handler))
    return c


def status(job_id: str, state: str, step: int = 0) -> dict:
    return {"id": job_id, "status": state, "step": step, "n_steps": 10, "t_star": 0.0,
            "wall_s": 0.0, "eta_s": None, "message": "", "name": job_id}


def test_events_with_multi_line_data_and_comments():
    """SSE data split over several ``data:`` lines is one event (the hand parser took each
    line as a document)."""
    doc = json.dumps(status("a", "successful"), indent=1)
    body = ": keep-alive\n\n" + "event: successful\n" + "".join(
        f"data: {line}\n" for line in doc.splitlines()) + "\n"

    def handler(request: httpx.Request) -> httpx.Response:
        assert request.url.path == "/jobs/events"
        assert request.url.params.get_list("id") == ["a"]
        return httpx.Response(200, text=body, headers={"content-type": "text/event-stream"})

    events = list(client_with(handler).events(["a"]))
    assert [e["status"] for e in events] == ["successful"]


def test_keep_alive_after_an_event_with_an_id_is_no_event():
    """The server's keep-alive comment while a job runs: after an event with an ``id:`` the SSE
    decoder dispatches it as an event with empty data (the sweep failed with a JSONDecodeError
    under load, where the jobs run long enough for a keep-alive)."""
    running, done = status("a", "running", 3), status("a", "successful", 10)
    body = (f"event: running\nid: a:1.0\ndata: {json.dumps(running)}\n\n"
            ": ping\n\n"
            f"event: successful\nid: a:2.0\ndata: {json.dumps(done)}\n\n")

    def handler(request: httpx.Request) -> httpx.Response:
        return httpx.Response(200, text=body, headers={"content-type": "text/event-stream"})

    events = list(client_with(handler).events(["a"]))
    assert [e["status"] for e in events] == ["running", "successful"]


def test_busy_answers_are_retried_then_reported():
    calls = []

    def handler(request: httpx.Request) -> httpx.Response:
        calls.append(request)
        if len(calls) < 3:
            return httpx.Response(503, json={"detail": "busy"})
        return httpx.Response(200, json={"status": "ok", "executor": "local", "workers": 1})

    assert client_with(handler).health()["status"] == "ok"
    assert len(calls) == 3

    def always_busy(request: httpx.Request) -> httpx.Response:
        return httpx.Response(503, json={"detail": "busy"})

    with pytest.raises(PipebedError, match="503"):
        client_with(always_busy).health()


def test_a_post_that_reached_the_server_is_not_repeated():
    calls = []

    def handler(request: httpx.Request) -> httpx.Response:
        calls.append(request)
        return httpx.Response(503, json={"detail": "busy"})

    with pytest.raises(PipebedError):
        client_with(handler).request("POST", "/jobs", idempotent=False, json={})
    assert len(calls) == 1


def test_sweep_follows_all_points_on_one_stream():
    posted: list[str] = []
    streams: list[list[str]] = []

    def handler(request: httpx.Request) -> httpx.Response:
        if request.method == "POST":
            job_id = f"j{len(posted)}"
            posted.append(job_id)
            return httpx.Response(201, json=status(job_id, "accepted"))
        if request.url.path == "/jobs/events":
            ids = request.url.params.get_list("id")
            streams.append(ids)
            text = "".join(f"event: successful\ndata: {json.dumps(status(i, 'successful'))}\n\n"
                           for i in ids)
            return httpx.Response(200, text=text, headers={"content-type": "text/event-stream"})
        if request.url.path.endswith("/results"):
            return httpx.Response(200, json={"mean": {"x": 1.0}})
        return httpx.Response(200, json=status(request.url.path.split("/")[2], "successful"))

    scene = {"fluid": {"density": 1000.0, "kinematic_viscosity": 1e-6},
             "domain": {"kind": "periodic", "size": [1e-3, 1e-3, 1e-3]}, "run": {"steps": 2}}
    points = client_with(handler).sweep(scene, {"run.steps": [1, 2, 3]}, progress=False)
    assert streams == [["j0", "j1", "j2"]]
    assert [p.result for p in points] == [{"mean": {"x": 1.0}}] * 3
