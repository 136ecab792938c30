"""Start-up: how long until the first time step, with an empty kernel cache and after
``pipebed compile`` (docs/performance.md, "First run").

    .venv/bin/python benchmarks/bench_startup.py              # all (minutes: two compilations)
    .venv/bin/python benchmarks/bench_startup.py --no-cold-run
    .venv/bin/python benchmarks/bench_startup.py --cold-run-only

Every figure is the wall-clock (and CPU) seconds of a fresh process, with a fresh cache folder
of its own (``NUMBA_CACHE_DIR``; the repository's cache is not touched):

- ``cold run``: ``pipebed run scenes/first.toml`` with an empty cache, to its first step (what a
  new user met: the whole compilation inside the first job);
- ``compile, cold`` / ``compile, warm``: ``pipebed compile`` with an empty cache, then again
  (what ``scripts/serve.sh`` pays at each start);
- ``warm run``: the same first step once compiled;
- ``server job``: ``pipebed serve`` on that cache, from the submission of scenes/first.toml to the
  job's first step (a new worker process: imports, set-up, cached kernels).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

REPO = Path(__file__).resolve().parents[1]
SCENE = REPO / "scenes" / "first.toml"

FIRST_STEP = """
import json, sys, time
from pipebed.engine import Cancelled, Scene, run
from pipebed.engine.run import STEPPING
first = []
def progress(p):
    if p.phase == STEPPING and not first:
        first.append(time.time())
try:
    run(Scene.from_file(sys.argv[1]), sys.argv[2], progress=progress,
        should_stop=lambda: bool(first))
except Cancelled:
    pass
print(json.dumps({"first_step": first[0]}))
"""


def env_for(cache: Path, threads: int) -> dict[str, str]:
    return {**os.environ, "NUMBA_CACHE_DIR": str(cache), "NUMBA_NUM_THREADS": str(threads),
            "PIPEBED_THREADS_PER_WORKER": str(threads)}


def child_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def first_step(cache: Path, scratch: Path, threads: int) -> tuple[float, float]:
    """Wall seconds from the start of a Python process to the end of the scene's first step,
    and the CPU seconds of the whole process (it stops after that step)."""
    out = scratch / f"run-{time.monotonic_ns()}.zarr"
    start, cpu = time.time(), child_cpu()
    done = subprocess.run([sys.executable, "-c", FIRST_STEP, str(SCENE), str(out)],
                          env=env_for(cache, threads), cwd=REPO, check=True,
                          capture_output=True, text=True)
    wall = json.loads(done.stdout.strip().splitlines()[-1])["first_step"] - start
    return wall, child_cpu() - cpu


def compile_once(cache: Path, threads: int) -> tuple[float, float]:
    start, cpu = time.time(), child_cpu()
    subprocess.run([sys.executable, "-m", "pipebed.cli", "compile"],
                   env=env_for(cache, threads), cwd=REPO, check=True, capture_output=True)
    return time.time() - start, child_cpu() - cpu


def server_job(cache: Path, scratch: Path, threads: int) -> tuple[float, list[str]]:
    """Seconds from the submission of the scene to its first step, and the messages seen."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    url = f"http://127.0.0.1:{port}"
    proc = subprocess.Popen([sys.executable, "-m", "pipebed.cli", "serve",
                             "--port", str(port), "--data-dir", str(scratch / "data")],
                            env=env_for(cache, threads),
                            cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        for _ in range(600):
            try:
                if httpx.get(f"{url}/health", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                time.sleep(0.1)
        else:
            raise SystemExit("the server did not start")
        from pipebed.engine import Scene

        body = json.loads(Scene.from_file(SCENE).to_json())
        start = time.time()
        job = httpx.post(f"{url}/jobs", json=body, timeout=30).json()
        messages: list[str] = []
        deadline = start + 600
        while time.time() < deadline:
            info = httpx.get(f"{url}/jobs/{job['id']}", timeout=30).json()
            if info["message"] and info["message"] not in messages:
                messages.append(info["message"])
            if info["step"] >= 1 or info["status"] in ("successful", "failed"):
                break
            time.sleep(0.1)
        elapsed = time.time() - start
        httpx.delete(f"{url}/jobs/{job['id']}", timeout=30)
        return elapsed, messages
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--threads", type=int, default=1, help="Numba threads (default 1)")
    part = ap.add_mutually_exclusive_group()
    part.add_argument("--no-cold-run", action="store_true",
                      help="skip the first run with an empty cache (the longest figure)")
    part.add_argument("--cold-run-only", action="store_true",
                      help="only the first run with an empty cache")
    args = ap.parse_args()
    rows: list[tuple[str, float, float | None]] = []

    def row(label: str, wall: float, cpu: float | None) -> None:
        rows.append((label, wall, cpu))
        print(f"{label}: {wall:.1f} s wall" + ("" if cpu is None else f", {cpu:.1f} s CPU"),
              flush=True)

    with tempfile.TemporaryDirectory(prefix="pipebed-startup-") as tmp:
        scratch = Path(tmp)
        if not args.no_cold_run:
            row("first step, empty cache", *first_step(scratch / "cold", scratch, args.threads))
        if not args.cold_run_only:
            cache = scratch / "cache"
            row("pipebed compile, empty cache", *compile_once(cache, args.threads))
            row("pipebed compile, cached", *compile_once(cache, args.threads))
            row("first step after pipebed compile", *first_step(cache, scratch, args.threads))
            seconds, messages = server_job(cache, scratch, args.threads)
            row("server: submission to the job's first step, after pipebed compile", seconds,
                None)
            print(f"  job messages seen: {messages}")
    load = os.getloadavg()
    print(f"\n{platform.machine()}, {os.cpu_count()} cores, load average {load[0]:.1f}, "
          f"{args.threads} Numba thread(s), scene {SCENE.relative_to(REPO)}\n")
    print("| start | wall s | CPU s |\n| --- | ---: | ---: |")
    for label, wall, cpu in rows:
        print(f"| {label} | {wall:.1f} | {'' if cpu is None else f'{cpu:.1f}'} |")


if __name__ == "__main__":
    main()
