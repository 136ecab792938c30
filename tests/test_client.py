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

import engine
from client import Client, JobFailed, NotFound, SceneRejected, Unauthorized, sweep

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
    assert "client" in capsys.readouterr().err  # the tqdm bar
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
    assert from_toml.result()["steps"] == 60
    assert from_model.result()["steps"] == 60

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
    with pytest.raises(NotFound):
        client.job("0" * 32).status()
    with Client(server.url, token="wrong") as intruder, pytest.raises(Unauthorized):
        intruder.jobs()
    assert Client(server.url).health()["status"] == "ok"


def test_sweep_runs_a_batch_of_three(server: ServerProcess):
    velocities = [0.005, 0.01, 0.02]
    points = sweep(
        tiny_scene(steps=60, name="sweep"),
        {"flow.bulk_velocity": velocities},
        url=server.url,
        token=TOKEN,
        progress=False,
    )
    assert [p.params for p in points] == [{"flow.bulk_velocity": u} for u in velocities]
    assert all(p.error is None and p.result is not None for p in points)
    flow_rates = [p.result["mean"]["flow_rate"] for p in points]
    area = tiny_scene()["domain"]["size"][1] * tiny_scene()["domain"]["size"][2]
    np.testing.assert_allclose(flow_rates, np.array(velocities) * area, rtol=1e-6)


def test_connection_errors_are_retried(tmp_path: Path):
    port = free_port()
    with Client(f"http://127.0.0.1:{port}", retry_for=0.5) as c, pytest.raises(httpx.ConnectError):
        c.health()
    srv = ServerProcess(tmp_path / "data", workers=1)
    starter = threading.Timer(1.0, srv.start)
    started = time.monotonic()
    starter.start()
    try:
        with Client(srv.url, retry_for=60) as c:
            assert c.health()["status"] == "ok"  # connection refused until the server is up
        assert time.monotonic() - started > 1.0
    finally:
        starter.join()
        srv.stop()
