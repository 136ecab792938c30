"""The server's one settings object (pydantic-settings; environment ``PIPEBED_<NAME>``)."""

from __future__ import annotations

import os
from pathlib import Path

from pydantic import Field, SecretStr
from pydantic_settings import BaseSettings, SettingsConfigDict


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
    dask: str | None = Field(None, description="address of a Dask scheduler to run jobs on")
    token: SecretStr | None = Field(None, description="bearer token required by every endpoint")
    max_cells: int = Field(20_000_000, ge=1, description="grid cells allowed per job")
    max_steps: int = Field(10_000_000, ge=1, description="time steps allowed per job")
    max_particles: int = Field(100_000, ge=0, description="particles allowed per job")
    max_queued: int = Field(1000, ge=1, description="accepted jobs waiting at once")
    max_body_bytes: int = Field(1_000_000, ge=1024, description="largest request body")
    checkpoint_interval: float | None = Field(
        None, gt=0, description="wall-clock s between checkpoints; default the scene's"
    )
    max_restarts: int = Field(3, ge=0, description="resumes after worker deaths before failing")
    poll_s: float = Field(0.5, gt=0, description="scheduler and event-stream period")
    shutdown_s: float = Field(30.0, ge=0, description="wait for workers to checkpoint on stop")
    max_viewers: int = Field(4, ge=1, description="3D views open at once (least recent closes)")
    viewer_idle_s: float = Field(
        600.0, gt=0, description="a 3D view without a browser this long is closed"
    )

    @property
    def database_path(self) -> Path:
        return self.database or self.data_dir / "jobs.sqlite"

    @property
    def threads(self) -> int:
        return self.threads_per_worker or max(1, (os.cpu_count() or 1) // self.workers)
