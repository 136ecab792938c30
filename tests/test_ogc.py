"""OGC API - Processes, Part 1: Core: the shapes in process, then OWSLib (an independent client)
against a real server on loopback running a tiny scene to its results."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from test_hardening import small_scene
from test_server import TOKEN, ServerProcess, numba_cache, tiny_scene

from pipebed.server.app import create_app
from pipebed.server.config import Settings
from pipebed.server.models import PROCESS_ID

__all__ = ["numba_cache"]  # the shared compile-once fixture of test_server.py
CORE = "http://www.opengis.net/spec/ogcapi-processes-1/1.0/conf/core"
REL = "http://www.opengis.net/def/rel/ogc/1.0"


@pytest.fixture()
def http(tmp_path: Path) -> TestClient:
    return TestClient(create_app(Settings(data_dir=tmp_path / "data")),
                      base_url="http://127.0.0.1")


def execute(http: TestClient, body: object) -> object:
    return http.post(f"/processes/{PROCESS_ID}/execution", content=json.dumps(body),
                     headers={"Content-Type": "application/json"})


def test_landing_conformance_and_process_description(http: TestClient):
    rels = {link["rel"] for link in http.get("/", headers={"Accept": "application/json"})
            .json()["links"]}
    assert {f"{REL}/conformance", f"{REL}/processes", f"{REL}/job-list", "service-desc"} <= rels
    assert CORE in http.get("/conformance").json()["conformsTo"]
    listed = http.get("/processes").json()["processes"]
    assert [p["id"] for p in listed] == [PROCESS_ID]
    assert listed[0]["jobControlOptions"] == ["async-execute"]
    described = http.get(f"/processes/{PROCESS_ID}").json()
    schema = described["inputs"]["scene"]["schema"]
    assert {"fluid", "domain", "run"} <= set(schema["properties"])
    assert {"summary", "store"} <= set(described["outputs"])
    assert http.get("/processes/nope").status_code == 404


def test_execute_is_asynchronous_with_status_info(http: TestClient):
    response = execute(http, {"inputs": {"scene": small_scene()}})
    assert response.status_code == 201, response.text
    info = response.json()
    assert response.headers["location"] == f"http://127.0.0.1/jobs/{info['jobID']}"
    assert info["processID"] == PROCESS_ID and info["type"] == "process"
    assert info["status"] == "accepted" and info["progress"] == 0
    assert {"created", "started", "finished", "updated", "links"} <= set(info)
    again = http.get(f"/jobs/{info['jobID']}").json()
    assert again["jobID"] == info["jobID"] and again["status"] == "accepted"
    listed = http.get("/jobs").json()
    assert listed["links"][0]["rel"] == "self" and listed["jobs"][0]["jobID"] == info["jobID"]


def test_execute_takes_toml_and_names_key_paths(http: TestClient):
    toml = ('[fluid]\ndensity = 1000.0\nkinematic_viscosity = 1e-6\n[domain]\nkind = "periodic"'
            '\nsize = [1e-3, 1e-3, 1e-3]\n[run]\nsteps = 5\n')
    for scene in (toml, {"value": toml, "mediaType": "application/toml"}):
        assert execute(http, {"inputs": {"scene": scene}}).status_code == 201
    bad = small_scene()
    bad["fluid"]["density"] = -1.0
    detail = execute(http, {"inputs": {"scene": bad}}).json()["detail"]
    assert detail[0]["path"] == "fluid.density"
    assert detail[0]["loc"] == ["body", "inputs", "scene", "fluid", "density"]
    missing = execute(http, {"scene": small_scene()})
    assert missing.status_code == 422 and "inputs" in missing.json()["detail"][0]["msg"]
    assert execute(http, {"inputs": {"scene": small_scene()}}).status_code == 201
    untyped = http.post(f"/processes/{PROCESS_ID}/execution",
                        content=json.dumps({"inputs": {"scene": small_scene()}}))
    assert untyped.status_code == 415


@pytest.mark.timeout(600, func_only=True)
def test_owslib_lists_executes_polls_and_fetches_results(tmp_path: Path):
    """OWSLib's OGC API - Processes client: list, describe, execute (async), then its generic
    request for the job's status and results (OWSLib has no job methods of its own)."""
    from owslib.ogcapi.processes import Processes

    srv = ServerProcess(tmp_path / "data", token=TOKEN, workers=1).start()
    try:
        api = Processes(srv.url, headers={"Authorization": f"Bearer {TOKEN}"})
        assert [p["id"] for p in api.processes()] == [PROCESS_ID]
        assert "scene" in api.process(PROCESS_ID)["inputs"]
        info = api.execute(PROCESS_ID, {"scene": tiny_scene(steps=20, name="ogc")}, async_=True)
        job_id = info["jobID"]
        assert api.response_headers["Location"].endswith(f"/jobs/{job_id}")
        deadline = time.monotonic() + 300
        while (status := api._request(path=f"jobs/{job_id}"))["status"] != "successful":
            assert status["status"] in ("accepted", "running"), status
            assert time.monotonic() < deadline, status
            time.sleep(0.5)
        assert status["progress"] == 100 and status["finished"]
        results = api._request(path=f"jobs/{job_id}/results")
        assert "mean" in results
    finally:
        srv.stop()
