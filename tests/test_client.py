"""``client.Client`` against a real server with real workers (see tests/test_server.py)."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from test_server import TOKEN, ServerProcess, free_port, numba_cache, tiny_scene

from pipebed import engine
from pipebed.client import (
    Client,
    InvalidRequest,
    Job,
    JobFailed,
    NotFound,
    SceneRejected,
    ServerUnavailable,
    Sweep,
    Unauthorized,
    sweep,
)
from pipebed.client.scenes import with_values
from pipebed.engine.scene import set_values

pytestmark = [
    pytest.mark.timeout(600, func_only=True),
    pytest.mark.usefixtures(numba_cache.__name__),
]

TOML_SCENE = """
name = "from-toml"
[fluid]
density = 1000.0
kinematic_viscosity = 1.0e-6
[domain]
kind = "periodic"
size = [1.0e-3, 1.0e-3, 1.0e-3]
[flow]
bulk_velocity = 0.01
[numerics]
dx = 1.25e-4
cfl = 0.5
[run]
steps = 60
"""


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    srv = ServerProcess(tmp_path_factory.mktemp("client") / "data", token=TOKEN).start()
    yield srv
    srv.stop()


@pytest.fixture()
def client(server: ServerProcess) -> Iterator[Client]:
    with Client(server.url, token=TOKEN) as c:
        yield c


def test_submit_wait_result_open_cancel(
    client: Client, tmp_path: Path, capsys: pytest.CaptureFixture[str]
):
    job = client.submit(tiny_scene(steps=200, name="client"))
    assert job.status() in ("accepted", "running")
    with pytest.raises(NotFound):
        client.request("GET", f"/jobs/{job.id}/results")
    info = job.wait(progress=True)
    assert info["status"] == "successful" and info["progress"] == 100
    bar = capsys.readouterr().err  # the tqdm bar: in steps, with the server's status
    assert "client" in bar and "200/200 steps" in bar and "successful" in bar
    page = job._repr_html_()
    assert "<progress" in page and "successful" in page and job.id in page
    summary = job.result()
    assert summary["steps"] == 200

    ds = job.open()
    assert ds.sizes["frame"] == len(ds["time"]) > 1
    particles = job.open(group="particles")
    assert particles["position"].shape[1:] == (2, 3)
    series = job.open(group="series")
    area = tiny_scene()["domain"]["size"][1] * tiny_scene()["domain"]["size"][2]
    np.testing.assert_allclose(series["flow_rate"].values[-1], 0.01 * area, rtol=1e-6)

    path = tmp_path / "scene.toml"
    path.write_text(TOML_SCENE)
    from_toml = client.submit(path)
    from_model = client.submit(engine.Scene.model_validate(tiny_scene(steps=60, name="model")))
    overridden = client.submit(path, set={"run.steps": 30, "name": "set"})
    assert from_toml.result()["steps"] == 60
    assert from_model.result()["steps"] == 60
    assert overridden.result()["steps"] == 30 and overridden.info()["name"] == "set"

    long = client.submit(tiny_scene(steps=50_000, name="cancelled"))
    assert long.cancel()["status"] == "dismissed"
    with pytest.raises(JobFailed) as failed:
        long.result()
    assert failed.value.status == "dismissed"
    assert long.id in {j.id for j in client.jobs(status="dismissed")}


def test_typed_errors(client: Client, server: ServerProcess):
    wrong = tiny_scene()
    wrong["numerics"]["cells"] = 8
    wrong["fluid"]["density"] = 0.0
    with pytest.raises(SceneRejected) as rejected:
        client.submit(wrong)
    assert set(rejected.value.paths) == {"numerics.cells", "fluid.density"}
    assert "numerics.cells" in str(rejected.value)
    with pytest.raises(NotFound, match="0" * 32):
        client.job("0" * 32)
    with pytest.raises(NotFound, match="no job 'nope'"):
        Job(client, "nope").open()  # not a zarr error
    with Client(server.url, token="wrong") as intruder, pytest.raises(Unauthorized):
        intruder.jobs()
    assert Client(server.url).health()["status"] == "ok"


def test_bad_status_filter_is_not_a_scene_error(client: Client):
    with pytest.raises(ValueError, match="'finished'.*accepted, running, successful"):
        client.jobs(status="finished")
    with pytest.raises(InvalidRequest) as refused:  # the server's own 422 for a query
        client.request("GET", "/jobs", params={"status": "finished"})
    assert not isinstance(refused.value, SceneRejected) and "status" in str(refused.value)
    assert "scene" not in str(refused.value)


def test_misspelt_scene_keys_get_suggestions(client: Client):
    wrong = tiny_scene()
    wrong["numerics"]["cells"] = 8
    wrong["fluid"]["densty"] = 1000.0
    with pytest.raises(SceneRejected) as rejected:
        client.submit(wrong)
    message = str(rejected.value)
    assert "numerics.cells: unknown key 'cells'; did you mean 'cells_per_diameter'?" in message
    assert "fluid.densty: unknown key 'densty'; did you mean 'density'?" in message


def test_scene_model_suggests_keys():
    """The suggestion is in the scene model's own errors (CLI, server and client share it)."""
    from pydantic import ValidationError

    from pipebed.engine.scene import format_errors

    data = tiny_scene()
    data["nmae"] = "x"
    data["run"]["stepz"] = 3
    data["species"][0]["zzz"] = 1
    data["fluid"]["density"] = -1.0
    with pytest.raises(ValidationError) as exc:
        engine.Scene.model_validate(data)
    lines = format_errors(exc.value)
    assert "nmae: unknown key 'nmae'; did you mean 'name'?" in lines
    assert "run.stepz: unknown key 'stepz'; did you mean 'steps'?" in lines
    unknown = "species.0.zzz: unknown key 'zzz'; the keys here are name, diameter"
    assert any(line.startswith(unknown) for line in lines)
    assert any(line.startswith("fluid.density:") for line in lines)  # other errors stay


@pytest.mark.parametrize(
    "values",
    [
        {"numerics.cells_per_diameter": 8},
        {"flow.bulk_velocity": 0.2, "run.seed": 3},
        {"species.0.diameter": 1e-3, "particles.1.position": [1e-4, 2e-4, 3e-4]},
        {"new.nested.key": True},
    ],
)
def test_client_set_is_the_engine_setter(values: dict):
    """``Client.submit(set=...)`` and the sweep use the CLI's ``--set`` rule."""
    base = tiny_scene()
    assert with_values(base, values) == set_values(base, values)
    assert base == tiny_scene()  # not modified


def test_sweep_runs_a_batch_of_three(server: ServerProcess):
    velocities = [0.005, 0.01, 0.02]
    points = sweep(
        tiny_scene(steps=60, name="sweep"),
        {"flow.bulk_velocity": velocities},
        url=server.url,
        token=TOKEN,
        progress=False,
    )
    assert isinstance(points, Sweep)
    assert [p.params for p in points] == [{"flow.bulk_velocity": u} for u in velocities]
    assert all(p.error is None and p.result is not None for p in points)
    flow_rates = [p.result["mean"]["flow_rate"] for p in points]
    area = tiny_scene()["domain"]["size"][1] * tiny_scene()["domain"]["size"][2]
    np.testing.assert_allclose(flow_rates, np.array(velocities) * area, rtol=1e-6)

    table = points.to_dataframe()
    assert list(table["flow.bulk_velocity"]) == velocities
    assert list(table["status"]) == ["successful"] * 3
    np.testing.assert_allclose(table["mean.flow_rate"], flow_rates)
    assert (table["steps"] == 60).all()
    page = points._repr_html_()
    assert page.count("<tr>") == 4 and "mean.flow_rate" in page


def test_server_down_is_an_error_within_seconds():
    url = f"http://127.0.0.1:{free_port()}"
    started = time.monotonic()
    with Client(url) as c, pytest.raises(ServerUnavailable) as down:
        c.jobs()
    assert time.monotonic() - started < 5.0
    assert url in str(down.value) and "pipebed serve" in str(down.value)
    assert isinstance(down.value, ConnectionError)


def test_connection_errors_are_retried_once_the_server_answered(tmp_path: Path):
    srv = ServerProcess(tmp_path / "data", workers=1).start()
    assert f"API docs       {srv.url}/docs" in srv.log.read_text()  # no token: docs are on
    with Client(srv.url, retry_for=60) as c:
        assert c.health()["status"] == "ok"
        links = {link["rel"] for link in c.request("GET", "/").json()["links"]}
        assert "service-doc" in links
        srv.stop()
        with pytest.raises(httpx.ConnectError):
            httpx.get(f"{srv.url}/health")
        starter = threading.Timer(1.0, srv.start)
        started = time.monotonic()
        starter.start()
        try:
            assert c.health()["status"] == "ok"  # connection refused until the server is back
            assert time.monotonic() - started > 1.0
        finally:
            starter.join()
            srv.stop()
