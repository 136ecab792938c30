"""Python client of the pipebed job service.

from client import Client
c = Client("http://127.0.0.1:8000", token=None)
job = c.submit("scenes/case1.toml")
job.wait()                      # tqdm progress bar
job.result()                    # summary statistics
ds = job.open()                 # xarray over HTTP; job.open(group="particles")
points = c.sweep(base, {"flow.bulk_velocity": [0.1, 0.2], "run.seed": [1, 2]})
"""

from client.errors import (
    JobFailed,
    NotFound,
    PipebedError,
    QueueFull,
    SceneRejected,
    Unauthorized,
)
from client.jobs import Client, Job, SweepPoint, sweep

__all__ = [
    "Client",
    "Job",
    "JobFailed",
    "NotFound",
    "PipebedError",
    "QueueFull",
    "SceneRejected",
    "SweepPoint",
    "Unauthorized",
    "sweep",
]
