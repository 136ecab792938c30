"""Load on the job server while a job runs: 200 submissions and 50 concurrent status pollers.

    .venv/bin/python benchmarks/load_server.py                # starts its own server (1 worker)
    .venv/bin/python benchmarks/load_server.py --url http://127.0.0.1:8000 --token T

Every loop is bounded and only 127.0.0.1 is accepted. Prints a markdown table (throughput, p50 and
p99 latency of ``GET /jobs/{id}`` and ``POST /jobs``) for docs/reliability.md; the submitted jobs
are dismissed at the end.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import platform
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from urllib.parse import urlparse

import httpx
import numpy as np

REPO = Path(__file__).resolve().parents[1]


def scene(steps: int, name: str) -> dict:
    """Particle-free 8^3 periodic box: a real job that keeps one worker busy."""
    return {
        "name": name,
        "fluid": {"density": 1000.0, "kinematic_viscosity": 1.0e-6},
        "domain": {"kind": "periodic", "size": [1.0e-3, 1.0e-3, 1.0e-3]},
        "flow": {"bulk_velocity": 0.01},
        "numerics": {"dx": 1.25e-4, "cfl": 0.5},
        "run": {"steps": steps, "output_interval": 10.0},
    }


def start_server(data_dir: Path) -> tuple[subprocess.Popen[bytes], str]:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    env = {
        **os.environ,
        "NUMBA_CACHE_DIR": str(REPO / ".cache" / "numba"),
        "PIPEBED_MAX_QUEUED": "1000",
        "PIPEBED_THREADS_PER_WORKER": "1",
    }
    code = f"from pipebed.server.app import serve; serve('127.0.0.1', {port}, {str(data_dir)!r}, 1)"
    proc = subprocess.Popen(
        [sys.executable, "-c", code],
        env=env,
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    url = f"http://127.0.0.1:{port}"
    for _ in range(300):
        try:
            if httpx.get(f"{url}/health", timeout=1).status_code == 200:
                return proc, url
        except httpx.TransportError:
            time.sleep(0.1)
    proc.kill()
    raise SystemExit("the server did not start")


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of one process (the server, without its workers)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def summary(name: str, latencies: list[float], elapsed: float) -> str:
    ms = np.array(latencies) * 1e3
    return (
        f"| {name} | {len(ms)} | {len(ms) / elapsed:.0f} | {np.percentile(ms, 50):.1f}"
        f" | {np.percentile(ms, 99):.1f} |"
    )


async def load(url: str, headers: dict[str, str], submissions: int, pollers: int, polls: int):
    limits = httpx.Limits(max_connections=pollers + 4)
    async with httpx.AsyncClient(base_url=url, headers=headers, timeout=60, limits=limits) as http:
        running = (await http.post("/jobs", json=scene(2_000_000, "load-runner"))).json()["id"]
        for _ in range(600):
            if (await http.get(f"/jobs/{running}")).json()["status"] == "running":
                break
            await asyncio.sleep(0.1)
        get_lat: list[float] = []
        post_lat: list[float] = []
        created: list[str] = []

        async def poller() -> None:
            for _ in range(polls):
                t0 = time.perf_counter()
                response = await http.get(f"/jobs/{running}")
                get_lat.append(time.perf_counter() - t0)
                response.raise_for_status()

        async def submitter() -> None:
            for i in range(submissions):
                t0 = time.perf_counter()
                response = await http.post("/jobs", json=scene(100, f"load-{i}"))
                post_lat.append(time.perf_counter() - t0)
                response.raise_for_status()
                created.append(response.json()["id"])

        t0 = time.perf_counter()
        await asyncio.gather(submitter(), *(poller() for _ in range(pollers)))
        elapsed = time.perf_counter() - t0
        progress = (await http.get(f"/jobs/{running}")).json()
        for job_id in [running, *created]:
            await http.delete(f"/jobs/{job_id}")
    return get_lat, post_lat, elapsed, progress


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--url", help="a running server (127.0.0.1 only); default: start one")
    parser.add_argument("--token")
    parser.add_argument("--submissions", type=int, default=200)
    parser.add_argument("--pollers", type=int, default=50)
    parser.add_argument("--polls", type=int, default=40, help="requests per poller")
    args = parser.parse_args()
    proc = None
    with tempfile.TemporaryDirectory() as tmp:
        if args.url:
            if urlparse(args.url).hostname not in ("127.0.0.1", "localhost"):
                raise SystemExit("load tests run against 127.0.0.1 only")
            url = args.url.rstrip("/")
        else:
            proc, url = start_server(Path(tmp) / "data")
        headers = {"Authorization": f"Bearer {args.token}"} if args.token else {}
        cpu_before = cpu_seconds(proc.pid) if proc else None
        try:
            get_lat, post_lat, elapsed, progress = asyncio.run(
                load(url, headers, args.submissions, args.pollers, args.polls)
            )
            server_cpu = cpu_seconds(proc.pid) - cpu_before if proc else None
        finally:
            if proc is not None:
                proc.terminate()
                proc.wait(timeout=60)
    print(f"machine: {platform.node()}, {os.cpu_count()} cores, Python {platform.python_version()}")
    print(
        f"{args.submissions} submissions + {args.pollers} pollers x {args.polls} requests in"
        f" {elapsed:.1f} s; the running job advanced to step {progress['step']}"
        f" ({progress['status']})\n"
    )
    print("| request | count | throughput (req/s) | p50 (ms) | p99 (ms) |")
    print("| --- | --- | --- | --- | --- |")
    print(summary("GET /jobs/{id}", get_lat, elapsed))
    print(summary("POST /jobs", post_lat, elapsed))
    if server_cpu is not None:
        requests = len(get_lat) + len(post_lat)
        print(
            f"\nserver process CPU: {server_cpu:.1f} s for {requests} requests"
            f" ({1e3 * server_cpu / requests:.1f} ms per request)"
        )


if __name__ == "__main__":
    main()
