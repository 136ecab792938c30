"""Resource limits and request hygiene of the job service, in process (no workers run).

The server is built by ``create_app`` and driven through Starlette's test client without its
lifespan, so submitted jobs stay queued: what is tested is what a request can make the server do.
"""

from __future__ import annotations

import json
import math
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError

from pipebed.engine import Scene
from pipebed.engine.scene import MAX_SCENE_ERRORS
from pipebed.server.app import create_app
from pipebed.server.config import Settings
from pipebed.server.files import DataDirLock

HOST = "http://127.0.0.1"


def small_scene(**run: Any) -> dict[str, Any]:
    return {
        "name": "small",
        "fluid": {"density": 1000.0, "kinematic_viscosity": 1.0e-6},
        "domain": {"kind": "periodic", "size": [1.5e-3, 1.5e-3, 1.5e-3]},
        "species": [{"name": "grain", "diameter": 5.0e-4, "density": 2500.0}],
        "particles": [{"species": "grain", "position": [6e-4, 6e-4, 6e-4]}],
        "numerics": {"dx": 1.25e-4, "cfl": 0.5},
        "run": {"steps": 10, **run},
    }


def client(tmp_path: Path, **settings: Any) -> TestClient:
    return TestClient(create_app(Settings(data_dir=tmp_path / "data", **settings)), base_url=HOST)


def post(http: TestClient, body: Any) -> Any:
    return http.post("/jobs", content=json.dumps(body),
                     headers={"Content-Type": "application/json"})


def crowd(n: int, point: list[float]) -> dict[str, Any]:
    scene = small_scene()
    scene["particles"] = [{"species": "grain", "position": point} for _ in range(n)]
    return scene


# ---- the scene model: linear validation, bounded errors ------------------------------------
def test_crowded_particles_give_few_errors_quickly():
    """1200 particles at one point: one error per particle at most, capped, in well under 1 s
    (before: every pair compared and reported, 46 s and a 97 MB error)."""
    start = time.perf_counter()
    with pytest.raises(ValidationError) as info:
        Scene.model_validate(crowd(1200, [6e-4, 6e-4, 6e-4]))
    elapsed = time.perf_counter() - start
    errors = info.value.errors()
    assert len(errors) == MAX_SCENE_ERRORS + 1
    assert "more errors not shown" in errors[-1]["msg"]
    assert sum(len(e["msg"]) for e in errors) < 10_000
    assert elapsed < 1.0


def test_unknown_species_among_thousands_give_a_short_error():
    """4000 species and 4000 particles of an unknown one (before: 140 MB of error text)."""
    scene = small_scene()
    scene["species"] = [{"name": f"s{i}", "diameter": 1e-5, "density": 2500.0}
                        for i in range(4000)]
    scene["particles"] = [{"species": "nope", "position": [6e-4, 6e-4, 6e-4]}] * 4000
    start = time.perf_counter()
    with pytest.raises(ValidationError) as info:
        Scene.model_validate(scene)
    assert time.perf_counter() - start < 2.0
    errors = info.value.errors()
    assert len(errors) <= MAX_SCENE_ERRORS + 1
    assert sum(len(e["msg"]) for e in errors) < 10_000
    assert "and 3992 more" in errors[0]["msg"]


def test_misspelt_species_gets_did_you_mean():
    scene = small_scene()
    scene["particles"][0]["species"] = "grian"
    with pytest.raises(ValidationError, match="did you mean 'grain'"):
        Scene.model_validate(scene)


def test_cell_list_finds_the_same_overlaps_as_all_pairs():
    """The cell list against the direct check of every earlier particle, periodic images
    included: the same particles are flagged."""
    import numpy as np

    rng = np.random.default_rng(3)
    size = np.array([4e-3, 3e-3, 3e-3])
    scene = small_scene()
    scene["domain"] = {"kind": "box", "size": size.tolist(), "walls": ["z-", "z+"]}
    scene["numerics"] = {"dx": 1.0e-4, "cfl": 0.5}
    scene["species"] = [{"name": "big", "diameter": 5e-4, "density": 2500.0},
                        {"name": "small", "diameter": 2.5e-4, "density": 2500.0}]
    pos = rng.uniform([0, 0, 3e-4], size - [0, 0, 3e-4], (120, 3))
    names = rng.choice(["big", "small"], 120)
    scene["particles"] = [{"species": str(n), "position": p.tolist()}
                          for n, p in zip(names, pos, strict=True)]
    radius = np.where(names == "big", 2.5e-4, 1.25e-4)
    expected = set()
    for i in range(len(pos)):
        d = pos[:i] - pos[i]
        d[:, :2] -= size[:2] * np.round(d[:, :2] / size[:2])
        if (np.linalg.norm(d, axis=1) < (radius[:i] + radius[i]) * (1 - 1e-9)).any():
            expected.add(i)
    assert len(expected) > 5
    with pytest.raises(ValidationError) as info:
        Scene.model_validate(scene)
    flagged = {e["loc"][1] for e in info.value.errors()
               if e["loc"][:1] == ("particles",) and "overlaps particle" in e["msg"]}
    shown = sorted(expected)[:MAX_SCENE_ERRORS]
    assert flagged == set(shown)


@pytest.mark.parametrize("path, value", [
    ("gravity", [0.0, 0.0, math.nan]),
    ("particles.0.position", [math.inf, 6e-4, 6e-4]),
    ("species.0.volume_fraction", math.nan),
    ("numerics.cfl", math.inf),
    ("flow.bulk_velocity", math.nan),
])
def test_nan_and_infinity_are_refused_everywhere(path: str, value: Any):
    from pipebed.engine.scene import set_values

    scene = set_values({**small_scene(), "flow": {"bulk_velocity": 0.01}}, {path: value})
    with pytest.raises(ValidationError) as info:
        Scene.model_validate(scene)
    assert any(".".join(map(str, e["loc"])).startswith(path.split(".")[0])
               for e in info.value.errors())


def test_deep_nesting_is_a_value_error():
    deep = "[" * 100_000 + "]" * 100_000
    with pytest.raises(ValueError, match="nested too deeply"):
        Scene.from_text('{"a": ' + deep + "}", "json")
    with pytest.raises(ValueError, match="nested too deeply"):
        Scene.from_text("a = " + deep, "toml")


def test_cell_count_does_not_wrap():
    """A dx that makes more than 2^63 cells stays a true count (before: numpy's product could
    wrap it to a small or zero number that passed the limits)."""
    scene = small_scene()
    scene["particles"] = []
    scene["species"] = []
    scene["domain"] = {"kind": "periodic", "size": [1.0, 1.0, 1.0]}
    scene["numerics"] = {"dx": 4.0e-7, "cfl": 0.5}
    d = Scene.model_validate(scene).derived()
    assert d.n_cells == 2_500_000**3
    assert d.memory_bytes > 2**63


def test_output_estimate_counts_field_snapshots():
    few = Scene.model_validate(small_scene(steps=1000)).derived().output_bytes
    every = Scene.model_validate(small_scene(steps=1000, field_interval=1e-9)).derived()
    assert every.output_bytes > 100 * few
    assert every.output_bytes > every.n_cells * 4 * 8 * 1000


# ---- the server: limits with key, estimate and limit ---------------------------------------
@pytest.mark.parametrize("override, key, words", [
    ({"numerics": {"dx": 1.25e-4, "cfl": 0.5, "markers": 10**9}}, "numerics.markers", "memory"),
    ({"numerics": {"dx": 1.25e-4, "cfl": 0.5, "particle_substeps": 10**12}},
     "numerics.particle_substeps", "run time"),
    ({"run": {"steps": 100, "field_interval": 1e-12}}, "run.field_interval", "results"),
    ({"numerics": {"dx": 1.0e-7, "cfl": 0.5}}, "numerics.dx", "grid cells"),
])
def test_each_resource_is_bounded_before_it_runs(tmp_path: Path, override, key, words):
    http = client(tmp_path, max_cells=10**9, max_steps=10**9, max_memory_bytes=2**30,
                  max_wall_s=86400.0, max_output_bytes=2**30)
    response = post(http, {**small_scene(), **override})
    assert response.status_code == 422, response.text
    detail = response.json()["detail"]
    assert detail[0]["path"] == key
    assert words in detail[0]["msg"] and "allows" in detail[0]["msg"] or "at most" in \
        detail[0]["msg"]


def test_a_gpu_job_is_refused_by_a_server_without_gpus(tmp_path: Path):
    scene = small_scene()
    scene["numerics"] = {**scene.get("numerics", {}), "device": "cuda"}
    response = post(client(tmp_path, gpus=0), scene)
    assert response.status_code == 422, response.text
    detail = response.json()["detail"][0]
    assert detail["path"] == "numerics.device" and "no GPU" in detail["msg"]


def test_a_server_with_gpus_elsewhere_queues_a_gpu_job(tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch):
    """The server's own host may have no GPU (they are on Dask workers): it queues the job for
    a GPU slot, while ``pipebed check`` on that host refuses the same scene with the reason."""
    from pipebed.engine.cuda import device
    from pipebed.engine.scene import Scene, format_errors

    monkeypatch.setattr(device, "unavailable_reason", lambda: "no CUDA GPU is visible")
    scene = small_scene()
    scene["numerics"] = {**scene.get("numerics", {}), "device": "cuda"}
    response = post(client(tmp_path, gpus=1), scene)
    assert response.status_code == 201, response.text
    with pytest.raises(ValidationError) as refused:
        Scene.model_validate(scene)
    assert format_errors(refused.value) == [
        "numerics.device: device 'cuda' cannot run here: no CUDA GPU is visible"]
    scene["numerics"]["precision"] = "float32"
    response = post(client(tmp_path / "b", gpus=1), scene)
    assert response.status_code == 422
    assert response.json()["detail"][0]["path"] == "numerics.precision"


def test_full_data_directory_answers_507(tmp_path: Path):
    http = client(tmp_path, disk_reserve_bytes=2**62)
    response = post(http, small_scene())
    assert response.status_code == 507
    assert "full" in response.json()["detail"]


def test_crowded_scene_answers_422_fast_while_others_are_served(tmp_path: Path):
    http = client(tmp_path)
    job = post(http, small_scene()).json()["id"]
    times: list[float] = []
    done = threading.Event()

    def poll() -> None:
        while not done.is_set():
            start = time.perf_counter()
            assert http.get(f"/jobs/{job}").status_code == 200
            times.append(time.perf_counter() - start)

    poller = threading.Thread(target=poll)
    poller.start()
    start = time.perf_counter()
    response = post(http, crowd(1200, [6e-4, 6e-4, 6e-4]))
    elapsed = time.perf_counter() - start
    done.set()
    poller.join()
    assert response.status_code == 422
    assert len(response.content) < 20_000
    assert elapsed < 1.0
    assert times and max(times) < 1.0


def test_nan_and_deep_json_bodies_answer_422(tmp_path: Path):
    http = client(tmp_path)
    text = json.dumps(small_scene()).replace('"steps": 10', '"steps": 10, "t_end": 1e999')
    assert http.post("/jobs", content=text,
                     headers={"Content-Type": "application/json"}).status_code == 422
    deep = '{"run": ' + "[" * 50_000 + "]" * 50_000 + "}"
    response = http.post("/jobs", content=deep, headers={"Content-Type": "application/json"})
    assert response.status_code == 422
    toml_deep = "a = " + "[" * 50_000 + "]" * 50_000
    response = http.post("/jobs", content=toml_deep,
                         headers={"Content-Type": "application/toml"})
    assert response.status_code == 422


# ---- cross-site requests ----------------------------------------------------------------
def test_a_body_without_content_type_is_refused(tmp_path: Path):
    """A cross-site form post carries no JSON media type: 415, not a queued job."""
    http = client(tmp_path)
    response = http.post("/jobs", content=json.dumps(small_scene()))
    assert response.status_code == 415
    assert http.get("/jobs").json()["count"] == 0


def test_a_foreign_host_header_is_refused(tmp_path: Path):
    """DNS rebinding: a page on evil.example resolving to 127.0.0.1 sends its own Host."""
    http = client(tmp_path)
    assert http.get("/jobs", headers={"Host": "evil.example"}).status_code == 400
    assert http.get("/jobs").status_code == 200
    other = client(tmp_path / "b", allowed_hosts=["pipebed.lab"])
    assert other.get("/jobs", headers={"Host": "pipebed.lab:8000"}).status_code == 200


# ---- limits under concurrency --------------------------------------------------------------
def test_queue_admission_is_atomic(tmp_path: Path):
    """20 concurrent posts against max_queued = 5: exactly 5 accepted (before: 12 got in)."""
    http = client(tmp_path, max_queued=5)
    codes: list[int] = []
    barrier = threading.Barrier(20)

    def submit() -> None:
        barrier.wait()
        codes.append(post(http, small_scene()).status_code)

    threads = [threading.Thread(target=submit) for _ in range(20)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert codes.count(201) == 5
    assert codes.count(429) == 15


def test_token_from_a_file(tmp_path: Path):
    secret = tmp_path / "token"
    secret.write_text("s3cret\n")
    http = client(tmp_path, token_file=secret)
    assert http.get("/jobs").status_code == 401
    assert http.get("/jobs", headers={"Authorization": "Bearer s3cret"}).status_code == 200


def test_second_server_on_a_data_directory_is_refused(tmp_path: Path):
    first = DataDirLock(tmp_path)
    first.acquire()
    try:
        with pytest.raises(RuntimeError, match="another pipebed server"):
            DataDirLock(tmp_path).acquire()
    finally:
        first.release()
    second = DataDirLock(tmp_path)
    second.acquire()
    second.release()


def test_names_are_bounded():
    scene = small_scene()
    scene["name"] = "x" * 201
    with pytest.raises(ValidationError, match="at most 200"):
        Scene.model_validate(scene)


@pytest.mark.parametrize("status, body, headers", [
    (500, b"<html>proxy error</html>", {}),
    (422, b'["not", "a", "dict"]', {"content-type": "application/json"}),
    (422, b'{"detail": [1, {"loc": 5, "msg": "odd"}, {"loc": ["query", "x"]}]}',
     {"content-type": "application/json"}),
    (429, b'{"detail": "full"}', {"content-type": "application/json",
                                  "retry-after": "Wed, 21 Oct 2015 07:28:00 GMT"}),
    (404, b"", {}),
    (502, b"\xff\xfe" * 10_000, {"content-type": "application/json"}),
])
def test_client_errors_never_crash_on_odd_bodies(status: int, body: bytes, headers: dict):
    """Whatever an error answer holds, the client raises its own error with a bounded text."""
    import httpx

    from pipebed.client.errors import PipebedError, raise_for

    request = httpx.Request("GET", "http://127.0.0.1:1/jobs")
    response = httpx.Response(status, content=body, headers=headers, request=request)
    with pytest.raises(PipebedError) as info:
        raise_for(response)
    assert len(str(info.value)) < 5000


def test_links_come_from_configuration(tmp_path: Path):
    """``Location`` and links use ``public_url`` when set, never a forged Host."""
    http = client(tmp_path, public_url="https://pipebed.lab/api")
    response = post(http, small_scene())
    assert response.status_code == 201
    job = response.json()["id"]
    assert response.headers["location"] == f"https://pipebed.lab/api/jobs/{job}"
    assert all(link["href"].startswith("https://pipebed.lab/api/")
               for link in response.json()["links"])
