"""Scale-out across hosts: the server and a Dask scheduler on one host, two Dask workers on two
others, made as network namespaces on this machine by the test itself.

The hosts share a bridge (10.77.0.0/24) inside the server's namespace and nothing else: no
address of the test's own namespace is involved, so all traffic stays between them. The test
talks to the server from a thread that joins the server's namespace. Each worker runs with the
server's data directory (its job database) hidden under an empty tmpfs, in a working directory
of its own; the jobs' stores go to a shared directory, the stand-in for a network file system.

A sweep of three small scenes runs there. One worker host then disappears mid-job: its link is
cut first (no goodbye reaches the others, as when a node loses power), then its processes are
killed and its namespace removed. The server re-queues the job after the heartbeat timeout and
it resumes from its checkpoint on the other worker; all three end ``successful`` with stores
identical to a local run of the same scenes. The figures (wall times, the delay from the loss
to the re-queue) are printed and written to ``hosts-figures.json`` beside the test's files.
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from test_server import (
    NUMBA_CACHE,
    REPO,
    SERVER_ENV,
    final_data,
    has_checkpoint,
    numba_cache,
    tiny_scene,
)

pytestmark = pytest.mark.timeout(600, func_only=True)
__all__ = ["numba_cache"]  # the shared compile-once fixture of test_server.py

SUBNET = "10.77.0"
SERVER_IP = f"{SUBNET}.1"
PORT, DASK_PORT = 8000, 8786
HEARTBEAT_TIMEOUT_S = 8.0
WORKER_TTL_S = 15
STEPS = 2500
SWEEP = [0.010, 0.012, 0.014]  # bulk velocities of the three scenes
CLONE_NEWNET = 0x40000000
BIN = Path(sys.executable).parent


def why_no_namespaces() -> str | None:
    """Why network namespaces cannot be made here (None when they can)."""
    if os.geteuid() != 0:
        return "making network namespaces needs root"
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2)"
    if not (BIN / "dask").exists():
        return "no `dask` command (pip install 'pipebed[dask]')"
    probe = f"pbprobe{os.getpid()}"
    made = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if made.returncode != 0:
        return f"`ip netns add` refused: {made.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], check=False)
    return None


def ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True)


class Hosts:
    """Three network namespaces: ``server`` (bridge 10.77.0.1) and workers ``w1``, ``w2``."""

    def __init__(self, root: Path) -> None:
        tag = f"pb{os.getpid() % 100_000}"
        self.ns = {name: f"{tag}{name}" for name in ("server", "w1", "w2")}
        self.addr = {"server": SERVER_IP, "w1": f"{SUBNET}.11", "w2": f"{SUBNET}.12"}
        self.root = root
        self.procs: dict[str, subprocess.Popen[bytes]] = {}

    def up(self) -> None:
        server = self.ns["server"]
        for ns in self.ns.values():
            ip("netns", "add", ns)
            ip("-n", ns, "link", "set", "lo", "up")
        # A fixed address: a bridge otherwise takes its ports' lowest one, which changes when
        # a port goes, and the hosts' ARP caches would black-hole the server for seconds.
        ip("-n", server, "link", "add", "br0", "address", "02:77:00:00:00:01", "type", "bridge")
        ip("-n", server, "addr", "add", f"{SERVER_IP}/24", "dev", "br0")
        ip("-n", server, "link", "set", "br0", "up")
        for name in ("w1", "w2"):
            port = f"to{name}"
            ip("-n", server, "link", "add", port, "type", "veth", "peer", "name", "eth0",
               "netns", self.ns[name])
            ip("-n", server, "link", "set", port, "master", "br0", "up")
            ip("-n", self.ns[name], "addr", "add", f"{self.addr[name]}/24", "dev", "eth0")
            ip("-n", self.ns[name], "link", "set", "eth0", "up")

    def start(self, name: str, host: str, args: list[str], env: dict[str, str], cwd: Path,
              hide: Path | None = None) -> subprocess.Popen[bytes]:
        """A process on ``host``; ``hide`` is covered by an empty tmpfs in its view of the
        file system (``ip netns exec`` gives it a mount namespace of its own)."""
        hiding = ["sh", "-c", 'mount -t tmpfs -o size=1m tmpfs "$0" && exec "$@"', str(hide)]
        command = ["ip", "netns", "exec", self.ns[host], *(hiding if hide else []), *args]
        with (self.root / f"{name}.log").open("ab") as log:
            proc = subprocess.Popen(command, env=env, cwd=cwd, stdout=log, stderr=log)
        self.procs[name] = proc
        return proc

    def log(self, name: str) -> str:
        return (self.root / f"{name}.log").read_text(errors="replace")

    def host_of(self, pid: int) -> str | None:
        found = subprocess.run(["ip", "netns", "identify", str(pid)], capture_output=True,
                               text=True).stdout.split()
        return next((name for name, ns in self.ns.items() if ns in found), None)

    def kill_processes(self, host: str) -> None:
        pids = subprocess.run(["ip", "netns", "pids", self.ns[host]], capture_output=True,
                              text=True).stdout.split()
        for pid in pids:
            with contextlib.suppress(ProcessLookupError):
                os.kill(int(pid), signal.SIGKILL)

    def lose(self, host: str) -> None:
        """The host disappears: link cut first (nothing reaches the others), then its
        processes killed and its namespace removed."""
        ip("-n", self.ns["server"], "link", "del", f"to{host}")
        self.kill_processes(host)
        ip("netns", "del", self.ns[host])
        del self.ns[host]

    def down(self) -> None:
        for host in list(self.ns):
            self.kill_processes(host)
        for proc in self.procs.values():
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=10)
        for ns in self.ns.values():
            subprocess.run(["ip", "netns", "del", ns], check=False, capture_output=True)


class InNamespace:
    """HTTP to the server from a thread that has joined the server's network namespace."""

    def __init__(self, ns: str, base_url: str) -> None:
        self._pool = ThreadPoolExecutor(1, initializer=self._enter, initargs=(ns,))
        self._client: httpx.Client | None = None
        self.base_url = base_url

    @staticmethod
    def _enter(ns: str) -> None:
        libc = ctypes.CDLL(None, use_errno=True)
        fd = os.open(f"/var/run/netns/{ns}", os.O_RDONLY)
        try:
            if libc.setns(fd, CLONE_NEWNET) != 0:
                raise OSError(ctypes.get_errno(), "setns")
        finally:
            os.close(fd)

    def _call(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        if self._client is None:
            self._client = httpx.Client(base_url=self.base_url, timeout=10)
        return self._client.request(method, path, **kwargs)

    def request(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        return self._pool.submit(self._call, method, path, **kwargs).result()

    def get(self, path: str) -> httpx.Response:
        return self.request("GET", path)

    def close(self) -> None:
        if self._client is not None:
            self._pool.submit(self._client.close).result()
        self._pool.shutdown()


def poll(what: Callable[[], Any], timeout: float, message: str) -> Any:
    deadline = time.monotonic() + timeout
    while True:
        with contextlib.suppress(httpx.TransportError):
            if got := what():
                return got
        assert time.monotonic() < deadline, message
        time.sleep(0.2)


@pytest.fixture()
def hosts(tmp_path: Path) -> Iterator[Hosts]:
    if reason := why_no_namespaces():
        pytest.skip(reason)
    made = Hosts(tmp_path)
    try:
        made.up()
        yield made
    finally:
        made.down()


def scenes(steps: int = STEPS) -> list[dict[str, Any]]:
    return [tiny_scene(steps=steps, name=f"sweep-{i}", bulk_velocity=u)
            for i, u in enumerate(SWEEP)]


def local_reference(out: Path, sweep: list[dict[str, Any]], env: dict[str, str]
                    ) -> subprocess.Popen[bytes]:
    """The same scenes run by the engine in a plain local process."""
    code = (
        "import json, sys\nfrom pipebed import engine\n"
        "for i, data in enumerate(json.loads(sys.argv[1])):\n"
        "    scene = engine.Scene.model_validate(data)\n"
        f"    summary = engine.run(scene, {str(out)!r} + f'/{{i}}.zarr')\n"
        f"    open({str(out)!r} + f'/{{i}}.json', 'w').write(json.dumps(summary))\n"
    )
    out.mkdir()
    return subprocess.Popen([sys.executable, "-c", code, json.dumps(sweep)], env=env, cwd=REPO)


class Cluster:
    """The server, the Dask scheduler and the workers on the test's hosts."""

    def __init__(self, hosts: Hosts, root: Path) -> None:
        self.hosts, self.root = hosts, root
        self.data_dir, self.shared = root / "server-data", root / "shared-results"
        self.data_dir.mkdir()
        self.shared.mkdir()
        self.env = {**os.environ, **SERVER_ENV, "NUMBA_CACHE_DIR": str(NUMBA_CACHE)}
        self.http = InNamespace(hosts.ns["server"], f"http://{SERVER_IP}:{PORT}")

    def start_scheduler(self) -> None:
        env = {**self.env, "DASK_DISTRIBUTED__SCHEDULER__WORKER_TTL": f"{WORKER_TTL_S}s"}
        self.hosts.start("scheduler", "server", [
            str(BIN / "dask"), "scheduler", "--host", SERVER_IP, "--port", str(DASK_PORT),
            "--no-dashboard"], env, self.root)
        time.sleep(1.0)  # listening before clients and workers connect

    def start_server(self) -> None:
        env = {
            **self.env,
            "PIPEBED_RESULTS": str(self.shared),
            "PIPEBED_HEARTBEAT_TIMEOUT_S": str(HEARTBEAT_TIMEOUT_S),
            "PIPEBED_MAX_RESTARTS": "3",
        }
        code = (
            "from pipebed.server.app import serve; "
            f"serve({SERVER_IP!r}, {PORT}, {str(self.data_dir)!r}, 2, "
            f"'tcp://{SERVER_IP}:{DASK_PORT}', None)"
        )
        self.hosts.start("server", "server", [sys.executable, "-c", code], env, REPO)
        poll(lambda: self.http.get("/health").status_code == 200, 90,
             f"the server did not come up:\n{self.hosts.log('server')}")
        assert self.http.get("/health").json()["executor"] == "dask"

    def start_worker(self, name: str) -> None:
        """A Dask worker (no nanny: one process) in a home of its own, blind to the data
        directory."""
        home = self.root / f"{name}-home"
        home.mkdir(exist_ok=True)
        self.hosts.start(name, name, [
            str(BIN / "dask"), "worker", f"tcp://{SERVER_IP}:{DASK_PORT}", "--host",
            self.hosts.addr[name], "--name", name, "--nthreads", "1", "--no-nanny",
            "--no-dashboard", "--local-directory", str(home / "dask"), "--death-timeout", "120",
        ], self.env, home, hide=self.data_dir)

    def kill(self, name: str) -> None:
        proc = self.hosts.procs[name]
        proc.kill()
        proc.wait(timeout=30)

    def submit(self, scenes: list[dict[str, Any]]) -> list[str]:
        ids = []
        for scene in scenes:
            answer = self.http.request("POST", "/jobs", json=scene)
            assert answer.status_code == 201, answer.text
            ids.append(answer.json()["id"])
        return ids

    def job(self, job_id: str) -> dict[str, Any]:
        info = self.http.get(f"/jobs/{job_id}").json()
        assert info["status"] not in ("failed", "dismissed"), info
        return info

    def row(self, job_id: str) -> dict[str, Any]:
        """The job's row, read by the test (on the server's host) for the worker's pid."""
        with contextlib.closing(sqlite3.connect(self.data_dir / "jobs.sqlite", timeout=10)) as c:
            c.row_factory = sqlite3.Row
            return dict(c.execute("SELECT * FROM jobs WHERE id = ?", (job_id,)).fetchone())

    def store(self, job_id: str) -> Path:
        return self.shared / job_id / "store.zarr"

    def running_far(self, job_id: str, percent: int) -> int | None:
        """The worker's pid once the job runs past ``percent`` with a checkpoint."""
        info, row = self.job(job_id), self.row(job_id)
        if (info["status"] == "running" and info["progress"] >= percent
                and has_checkpoint(self.store(job_id)) and row["worker_pid"]):
            return row["worker_pid"]
        return None

    def all_successful(self, ids: list[str]) -> list[dict[str, Any]] | None:
        infos = [self.job(j) for j in ids]
        return infos if all(i["status"] == "successful" for i in infos) else None

    def logs(self) -> str:
        return "\n".join(self.hosts.log(n) for n in self.hosts.procs)

    def same_as_local(self, ids: list[str], local: Path) -> None:
        for i, job_id in enumerate(ids):
            expected, got = final_data(local / f"{i}.zarr"), final_data(self.store(job_id))
            for name, values in expected.items():
                np.testing.assert_array_equal(got[name], values, err_msg=f"{job_id} {name}")
            summary = self.http.get(f"/jobs/{job_id}/results").json()
            assert summary["mean"] == json.loads((local / f"{i}.json").read_text())["mean"]


@pytest.fixture()
def cluster(hosts: Hosts, tmp_path: Path) -> Iterator[Cluster]:
    made = Cluster(hosts, tmp_path)
    try:
        yield made
    finally:
        made.http.close()


def figures(path: Path, **values: Any) -> None:
    path.write_text(json.dumps(values, indent=1))
    print(f"\n{path.stem}:", json.dumps(values))


def test_sweep_on_two_worker_hosts_survives_losing_one(cluster: Cluster, tmp_path: Path):
    begun = time.monotonic()
    sweep = scenes()
    reference = local_reference(tmp_path / "local", sweep, cluster.env)
    cluster.start_scheduler()
    cluster.start_server()
    for name in ("w1", "w2"):
        cluster.start_worker(name)
    up = time.monotonic()
    ids = cluster.submit(sweep)

    def victim() -> tuple[str, int] | None:
        return next(((j, pid) for j in ids if (pid := cluster.running_far(j, 30))), None)

    killed, pid = poll(victim, 240, "no job ran far enough to be lost:\n" + cluster.logs())
    lost = cluster.hosts.host_of(pid)
    assert lost in ("w1", "w2"), f"worker pid {pid} is on no worker host"
    # The worker has no path to the job database (the server has) but sees the results.
    assert (cluster.data_dir / "jobs.sqlite").exists()
    assert not Path(f"/proc/{pid}/root{cluster.data_dir}/jobs.sqlite").exists()
    assert Path(f"/proc/{pid}/root{cluster.store(killed)}/zarr.json").exists()
    progress_at_loss = cluster.job(killed)["progress"]
    cluster.hosts.lose(lost)
    t_lost = time.monotonic()

    poll(lambda: cluster.job(killed)["restarts"] >= 1, 120, "the lost job was not re-queued")
    t_requeued = time.monotonic()
    poll(lambda: cluster.row(killed)["attempt"] >= 2 and cluster.running_far(killed, 0), 180,
         "the lost job did not run again:\n" + cluster.logs())
    t_resumed = time.monotonic()
    resumed_at = cluster.job(killed)["progress"]
    final = poll(lambda: cluster.all_successful(ids), 300, "the sweep did not finish:\n"
                 + cluster.logs())
    done = time.monotonic()
    assert cluster.http.get(f"/jobs/{killed}/store/zarr.json").status_code == 200

    assert reference.wait(timeout=300) == 0
    cluster.same_as_local(ids, tmp_path / "local")
    assert final[ids.index(killed)]["restarts"] >= 1
    assert resumed_at >= 10, "the lost job started over instead of resuming"
    figures(tmp_path / "hosts-figures.json",
            hosts_up_s=round(up - begun, 1), sweep_s=round(done - up, 1),
            progress_at_loss_percent=progress_at_loss,
            requeue_after_loss_s=round(t_requeued - t_lost, 1),
            running_again_after_loss_s=round(t_resumed - t_lost, 1),
            resumed_at_percent=resumed_at, heartbeat_timeout_s=HEARTBEAT_TIMEOUT_S,
            dask_worker_ttl_s=WORKER_TTL_S, total_s=round(time.monotonic() - begun, 1),
            attempts=[cluster.row(j)["attempt"] for j in ids])


def test_server_and_scheduler_restarts_lose_no_job(cluster: Cluster, tmp_path: Path):
    """The server killed mid-job: the next one takes the running attempt over (same attempt,
    no restart). Then the Dask cluster killed mid-job (scheduler and worker): once a scheduler
    and a worker are back, the server's client reconnects, the silent attempt times out and the
    job resumes from its checkpoint. It ends as a local run does."""
    begun = time.monotonic()
    sweep = scenes(steps=3 * STEPS)[:1]
    reference = local_reference(tmp_path / "local", sweep, cluster.env)
    cluster.start_scheduler()
    cluster.start_server()
    cluster.start_worker("w1")
    [job_id] = cluster.submit(sweep)

    poll(lambda: cluster.running_far(job_id, 15), 240, "the job did not run:\n" + cluster.logs())
    cluster.kill("server")
    t_server_killed = time.monotonic()
    time.sleep(2.0)
    cluster.start_server()
    before = cluster.job(job_id)
    assert before["status"] == "running" and cluster.row(job_id)["attempt"] == 1
    poll(lambda: cluster.job(job_id)["progress"] > before["progress"], 60,
         "the job did not go on under the new server")
    t_taken_over = time.monotonic()

    progress = poll(lambda: cluster.running_far(job_id, 45) and cluster.job(job_id)["progress"],
                    180, "the job did not run far enough:\n" + cluster.logs())
    # The whole Dask cluster goes: scheduler and worker killed (a worker that only loses its
    # scheduler closes by itself, and runs its task to the end first).
    cluster.kill("scheduler")
    cluster.kill("w1")
    t_scheduler_killed = time.monotonic()
    cluster.start_scheduler()
    cluster.start_worker("w1")
    poll(lambda: cluster.row(job_id)["attempt"] >= 2 and cluster.running_far(job_id, 0), 180,
         "the job did not run again after the scheduler restart:\n" + cluster.logs())
    t_resumed = time.monotonic()
    resumed_at = cluster.job(job_id)["progress"]
    [final] = poll(lambda: cluster.all_successful([job_id]), 300,
                   "the job did not finish:\n" + cluster.logs())
    assert reference.wait(timeout=300) == 0
    cluster.same_as_local([job_id], tmp_path / "local")
    assert resumed_at >= progress - 20, "the job started over instead of resuming"
    figures(tmp_path / "restart-figures.json",
            server_takeover_after_kill_s=round(t_taken_over - t_server_killed, 1),
            running_again_after_scheduler_kill_s=round(t_resumed - t_scheduler_killed, 1),
            progress_at_scheduler_kill_percent=progress, resumed_at_percent=resumed_at,
            restarts=final["restarts"], attempts=cluster.row(job_id)["attempt"],
            total_s=round(time.monotonic() - begun, 1))
