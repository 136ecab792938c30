"""The server's one settings object (pydantic-settings; environment ``PIPEBED_<NAME>``)."""

from __future__ import annotations

import functools
import os
import socket
from pathlib import Path
from urllib.parse import urlsplit

import fsspec
from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from pipebed import storage


class Settings(BaseSettings):
    """Every knob of the server; environment variables ``PIPEBED_<NAME>`` set them too."""

    model_config = SettingsConfigDict(env_prefix="PIPEBED_")

    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    data_dir: Path = Path("pipebed-data")
    database: Path | None = Field(None, description="SQLite file; default DATA_DIR/jobs.sqlite")
    workers: int = Field(1, ge=1, description="jobs that run at once")
    threads_per_worker: int | None = Field(
        None, ge=1, description="Numba threads of each worker; default cores / workers"
    )
    gpus: int | None = Field(
        None, ge=0, description="GPUs for jobs with numerics.device = 'cuda', one job on each "
        "at a time beside the CPU workers; default the CUDA devices of this host (Dask: "
        "workers started with --resources GPU=1)",
    )
    dask: str | None = Field(None, description="address of a Dask scheduler to run jobs on")
    results: str | None = Field(
        None,
        description="where job stores are written and served from: a directory (or file:// URL) "
        "that every worker mounts at the same path, or an fsspec URL (s3://bucket/prefix; "
        "credentials from fsspec's configuration on each host); default DATA_DIR/jobs",
    )
    worker_url: str | None = Field(
        None,
        description="base URL at which Dask workers reach this server's internal routes; "
        "default http://HOST:PORT (the host's name when serving on every interface)",
    )
    token: SecretStr | None = Field(None, description="bearer token required by every endpoint")
    token_file: Path | None = Field(
        None, description="file holding the token (kept out of the process list)"
    )
    public_url: str | None = Field(
        None,
        description="base URL of the links the server writes (default: from the Host header, "
        "which allowed_hosts restricts)",
    )
    allowed_hosts: list[str] = Field(
        ["127.0.0.1", "localhost", "::1"],
        description="Host header names answered (DNS-rebinding guard); the host served on is added",
    )
    max_cells: int = Field(20_000_000, ge=1, description="grid cells allowed per job")
    max_steps: int = Field(10_000_000, ge=1, description="time steps allowed per job")
    max_particles: int = Field(100_000, ge=0, description="particles allowed per job")
    max_memory_bytes: int = Field(16 * 2**30, ge=1, description="estimated memory per job")
    max_wall_s: float = Field(30 * 86400.0, gt=0, description="estimated run time per job")
    max_output_bytes: int = Field(100 * 2**30, ge=1, description="estimated store size per job")
    disk_reserve_bytes: int = Field(
        256 * 2**20, ge=0, description="free space kept in the data directory; below it, 507"
    )
    max_queued: int = Field(1000, ge=1, description="accepted jobs waiting at once")
    max_body_bytes: int = Field(1_000_000, ge=1024, description="largest request body")
    checkpoint_interval: float | None = Field(
        None, gt=0, description="wall-clock s between checkpoints; default the scene's"
    )
    max_restarts: int = Field(3, ge=0, description="resumes after worker deaths before failing")
    retention_s: float | None = Field(
        None, gt=0, description="finished jobs older than this are deleted, files and record"
    )
    max_history: int = Field(
        10_000, ge=1, description="finished job records kept; the oldest beyond are deleted"
    )
    heartbeat_timeout_s: float = Field(
        60.0, gt=0, description="a running job silent this long is resumed elsewhere or failed"
    )
    poll_s: float = Field(0.5, gt=0, description="scheduler and event-stream period")
    shutdown_s: float = Field(30.0, ge=0, description="wait for workers to checkpoint on stop")
    max_viewers: int = Field(4, ge=1, description="3D views open at once (least recent closes)")
    viewer_idle_s: float = Field(
        600.0, gt=0, description="a 3D view without a browser this long is closed"
    )

    @field_validator("results")
    @classmethod
    def _results_url(cls, value: str | None) -> str | None:
        """A path, or a URL of a file system that fsspec knows and can load here (s3:// needs
        s3fs): refused at start rather than at the first job."""
        if value is None or "://" not in value:
            return value
        try:
            fsspec.get_filesystem_class(value.partition("://")[0])
        except (ImportError, ValueError) as exc:
            raise ValueError(f"results {value!r}: {exc}") from exc
        return value

    @model_validator(mode="after")
    def _token_from_file(self) -> Settings:
        if self.token is None and self.token_file is not None:
            token = self.token_file.read_text().strip()
            if not token:
                raise ValueError(f"token_file {self.token_file} is empty")
            self.token = SecretStr(token)
        return self

    @property
    def hosts(self) -> list[str]:
        """The names the Host header may carry: allowed_hosts and the host served on."""
        wildcard = self.host in ("0.0.0.0", "::", "")
        internal = urlsplit(self.internal_url).hostname
        return [*self.allowed_hosts, *([] if wildcard else [self.host]),
                *([internal] if internal else [])]

    @property
    def results_dir(self) -> storage.Place:
        """A local folder (``Path``) or an object-storage ``Location`` (pipebed/storage.py)."""
        return storage.location(self.results) if self.results else self.data_dir / "jobs"

    @property
    def internal_url(self) -> str:
        if self.worker_url:
            return self.worker_url.rstrip("/")
        host = socket.getfqdn() if self.host in ("0.0.0.0", "::", "") else self.host
        host = f"[{host}]" if ":" in host else host
        return f"http://{host}:{self.port}"

    @property
    def database_path(self) -> Path:
        return self.database or self.data_dir / "jobs.sqlite"

    @property
    def gpu_count(self) -> int:
        return self.gpus if self.gpus is not None else cuda_devices()

    @property
    def threads(self) -> int:
        return self.threads_per_worker or max(1, (os.cpu_count() or 1) // self.workers)


@functools.cache
def cuda_devices() -> int:
    """How many CUDA devices this host has: none without Numba's CUDA target, under its
    simulator (a stand-in for tests, which set ``gpus`` themselves), or without a driver."""
    if os.environ.get("NUMBA_ENABLE_CUDASIM") == "1":
        return 0
    try:
        from numba import cuda

        return len(cuda.gpus) if cuda.is_available() else 0
    except Exception:  # noqa: BLE001 - no numba-cuda, no driver, a broken install
        return 0
