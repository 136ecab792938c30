"""One OGC API - Processes exchange with OWSLib against a fresh local server (for
docs/conventions.md): list, describe, execute, poll, results.

    .venv/bin/python benchmarks/ogc_exchange.py

Starts ``server.app.serve`` on a free 127.0.0.1 port with a temporary data directory, runs a
20-step scene of two spheres in a periodic box, prints each call and the server's answer
(abridged), then stops the server."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
from owslib.ogcapi.processes import Processes

from pipebed.engine.reference import two_grains

REPO = Path(__file__).resolve().parents[1]
SCENE = two_grains("ogc-demo", run={"steps": 20})


def abridged(doc: object, keys: tuple[str, ...]) -> str:
    if isinstance(doc, dict):
        doc = {k: doc[k] for k in keys if k in doc}
    return json.dumps(doc, indent=2, default=str)


def main() -> None:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    url = f"http://127.0.0.1:{port}"
    env = {**os.environ, "NUMBA_CACHE_DIR": os.environ.get(
        "NUMBA_CACHE_DIR", str(REPO / ".cache" / "numba"))}
    with tempfile.TemporaryDirectory() as data:
        code = f"from pipebed.server.app import serve; serve('127.0.0.1', {port}, {data!r}, 1)"
        proc = subprocess.Popen([sys.executable, "-c", code], cwd=REPO, env=env,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            for _ in range(300):
                try:
                    if httpx.get(f"{url}/health", timeout=1).status_code == 200:
                        break
                except httpx.TransportError:
                    time.sleep(0.2)
            api = Processes(url)
            print(">>> api.processes()")
            print(abridged(api.processes()[0], ("id", "title", "version", "jobControlOptions")))
            described = api.process("pipebed-simulation")
            print('>>> api.process("pipebed-simulation")["inputs"]["scene"]["schema"]["required"]')
            print(json.dumps(described["inputs"]["scene"]["schema"]["required"]))
            print('>>> api.execute("pipebed-simulation", {"scene": SCENE}, async_=True)')
            info = api.execute("pipebed-simulation", {"scene": SCENE}, async_=True)
            print(abridged(info, ("jobID", "processID", "type", "status", "progress", "created")))
            print(">>> api.response_headers['Location']")
            print(api.response_headers["Location"].replace(str(port), "PORT"))
            for _ in range(600):
                status = api._request(path=f"jobs/{info['jobID']}")
                if status["status"] not in ("accepted", "running"):
                    break
                time.sleep(0.5)
            print('>>> api._request(path=f"jobs/{job_id}")  # polled until it ends')
            print(abridged(status, ("jobID", "status", "progress", "started", "finished")))
            print('>>> api._request(path=f"jobs/{job_id}/results")')
            print(abridged(api._request(path=f"jobs/{info['jobID']}/results"),
                           ("steps", "t", "mean")))
        finally:
            proc.terminate()
            proc.wait(timeout=60)


if __name__ == "__main__":
    main()
