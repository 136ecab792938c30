"""dask-jobqueue's path end to end, without a batch system (docs/scale-out.md, SLURM).

dask-jobqueue's ``LocalCluster`` is its ``SLURMCluster`` with ``bash`` in place of ``sbatch``:
the same generated job script (prologue, ``python -m distributed.cli.dask_worker ...``) started
as a local process. This script starts one such worker, ``pipebed serve --dask ADDRESS`` in a
subprocess with its results in S3 (a moto server on 127.0.0.1, reached through fsspec's
configuration as a cluster would be), submits one small scene, waits until it is successful and
checks that the store in S3 holds the arrays of a plain local run, bit for bit. It prints the
timings, and the job script that ``SLURMCluster`` generates for the worked example of the docs
(generated only: nothing is submitted):

    PYTHONPATH=$PWD .venv/bin/python benchmarks/jobqueue_local.py
"""

from __future__ import annotations

import json
import logging
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import fsspec
import httpx
import numpy as np
import zarr

from pipebed import storage
from pipebed.engine import Scene, run
from pipebed.engine.reference import two_grains

SCENE = two_grains("jobqueue", run={"steps": 200, "output_interval": 1e-3, "field_interval": 5e-3})


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def arrays(source: object) -> dict[str, np.ndarray]:
    root = zarr.open_group(source, mode="r")
    out = {path: arr[...] for path, arr in root.arrays()}
    for name, group in root.groups():
        out |= {f"{name}/{path}": arr[...] for path, arr in group.arrays()}
    return out


def slurm_script() -> str:
    from dask_jobqueue import SLURMCluster

    cluster = SLURMCluster(
        cores=1, processes=1, job_cpu=32, memory="64GB", walltime="24:00:00",
        queue="compute",
        job_script_prologue=["export NUMBA_CACHE_DIR=/shared/pipebed/numba",
                             "export NUMBA_NUM_THREADS=32",
                             "export FSSPEC_S3_ENDPOINT_URL=https://s3.example.org"],
        scheduler_options={"host": "127.0.0.1"},  # head-node:8786 on a cluster
    )
    script = cluster.job_script()
    cluster.close()
    return script


def main() -> None:
    from dask_jobqueue.local import LocalCluster
    from moto.server import ThreadedMotoServer

    logging.getLogger("werkzeug").setLevel(logging.ERROR)
    moto = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    moto.start()
    host, port = moto.get_host_and_port()
    options = {"endpoint_url": f"http://{host}:{port}", "key": "demo", "secret": "demo"}
    os.environ.update(FSSPEC_S3=json.dumps(options), AWS_DEFAULT_REGION="us-east-1",
                      AWS_EC2_METADATA_DISABLED="true", NUMBA_NUM_THREADS="1")
    fsspec.config.conf["s3"] = options
    fsspec.filesystem("s3").mkdir("jobqueue-results")
    t0 = time.perf_counter()
    cluster = LocalCluster(cores=1, processes=1, memory="2GB", walltime="00:30:00",
                           scheduler_options={"host": "127.0.0.1"})
    cluster.scale(jobs=1)
    from distributed import Client

    with Client(cluster) as client:
        client.wait_for_workers(1, timeout=120)
    t_workers = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp:
        api_port = free_port()
        env = {**os.environ, "PIPEBED_RESULTS": "s3://jobqueue-results/jobs",
               "PIPEBED_THREADS_PER_WORKER": "1", "PIPEBED_POLL_S": "0.2"}
        code = ("from pipebed.server.app import serve; "
                f"serve('127.0.0.1', {api_port}, {tmp + '/data'!r}, 1, "
                f"{cluster.scheduler_address!r})")
        log = Path(tmp) / "server.log"
        with log.open("wb") as out:
            server = subprocess.Popen([sys.executable, "-c", code], env=env, stdout=out,
                                      stderr=out)
        base = f"http://127.0.0.1:{api_port}"
        try:
            while True:
                try:
                    if httpx.get(f"{base}/health", timeout=1).status_code == 200:
                        break
                except httpx.TransportError:
                    time.sleep(0.2)
            t1 = time.perf_counter()
            job_id = httpx.post(f"{base}/jobs", json=SCENE, timeout=30).json()["id"]
            while (job := httpx.get(f"{base}/jobs/{job_id}", timeout=30).json())["status"] \
                    not in ("successful", "failed"):
                time.sleep(0.2)
            t_job = time.perf_counter() - t1
            assert job["status"] == "successful", (job, log.read_text())
            served = httpx.get(f"{base}/jobs/{job_id}/store/zarr.json", timeout=30)
        finally:
            server.terminate()
            server.wait(60)
        run(Scene.model_validate(SCENE), Path(tmp) / "local.zarr")
        local = arrays(str(Path(tmp) / "local.zarr"))
        remote = arrays(storage.zarr_store(f"s3://jobqueue-results/jobs/{job_id}/store.zarr"))
        same = local.keys() == remote.keys() and all(
            np.array_equal(local[k], remote[k], equal_nan=local[k].dtype.kind == "f")
            for k in local)
    cluster.close()
    moto.stop()
    print(f"dask-jobqueue LocalCluster: worker up after {t_workers:.1f} s")
    print(f"job {job_id}: submitted -> successful in {t_job:.1f} s")
    print(f"GET /jobs/ID/store/zarr.json from S3: HTTP {served.status_code}")
    print(f"store in S3 bit-identical to a local run: {same}")
    print("SLURMCluster job script (generated, not submitted):")
    print(slurm_script())


if __name__ == "__main__":
    main()
