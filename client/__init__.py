"""Python client of the pipebed job service.

from pipebed.client import Client
c = Client("http://127.0.0.1:8000", token=None)
job = c.submit("scenes/case1.toml", set={"numerics.cells_per_diameter": 8})
job.wait()                      # tqdm progress bar
job.result()                    # summary statistics
ds = job.open()                 # xarray over HTTP; job.open(group="particles")
points = c.sweep(base, {"flow.bulk_velocity": [0.1, 0.2], "run.seed": [1, 2]})
points.to_dataframe()           # one row per point: parameters, job, summary
"""

from pipebed.client.errors import (
    InvalidRequest,
    JobFailed,
    NotFound,
    PipebedError,
    QueueFull,
    SceneRejected,
    ServerUnavailable,
    Unauthorized,
)
from pipebed.client.jobs import Client, Job, sweep
from pipebed.client.sweeps import Sweep, SweepPoint

__all__ = [
    "Client",
    "InvalidRequest",
    "Job",
    "JobFailed",
    "NotFound",
    "PipebedError",
    "QueueFull",
    "SceneRejected",
    "ServerUnavailable",
    "Sweep",
    "SweepPoint",
    "Unauthorized",
    "sweep",
]
