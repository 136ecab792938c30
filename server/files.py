"""Files on disk: a job's folder and write lock, the data directory's lock, the disk reserve."""

from __future__ import annotations

import errno
import fcntl
import os
import shutil
import sqlite3
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from pipebed import storage


@dataclass(frozen=True)
class JobFiles:
    """Where a job keeps its files: ``RESULTS/ID/{store.zarr,lock,worker.log}``, the results
    directory being ``DATA_DIR/jobs`` unless configured (``Settings.results``)."""

    root: storage.Place
    """A local folder, or a prefix in object storage (pipebed/storage.py)."""

    @classmethod
    def at(cls, results_dir: storage.Place, job_id: str) -> JobFiles:
        return cls(storage.location(results_dir) / job_id)

    @property
    def store(self) -> storage.Place:
        return self.root / "store.zarr"

    @property
    def lock(self) -> Path:
        return storage.lock_path(self.root)

    @property
    def log(self) -> storage.Place:
        return self.root / "worker.log"


@contextmanager
def exclusive(
    path: Path, keep_trying: Callable[[], bool] = lambda: False, pause: float = 0.5
) -> Iterator[bool]:
    """Take the job's file lock; yields whether it was taken.

    Whoever writes a job's store holds this lock, so two workers never write one store, even
    when an orphaned worker of a killed server is still finishing its checkpoint. The kernel
    releases it when the holder dies, SIGKILL included. While the lock is held elsewhere it is
    tried again every ``pause`` seconds for as long as ``keep_trying()`` says so.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if not keep_trying():
                    yield False
                    return
                time.sleep(pause)
        yield True
    finally:
        os.close(fd)


class DataDirLock:
    """One server per data directory: an exclusive lock on ``DATA_DIR/server.lock``, held while
    the server runs (the kernel drops it when the process dies, however it dies)."""

    def __init__(self, data_dir: Path) -> None:
        self.path = Path(data_dir) / "server.lock"
        self._fd: int | None = None

    def acquire(self) -> None:
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "another process"
            os.close(fd)
            raise RuntimeError(
                f"another pipebed server (pid {holder}) serves the data directory "
                f"{self.path.parent}; stop it or give this one another --data-dir"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        self._fd = fd

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


def disk_full(exc: BaseException) -> bool:
    """Whether an error says that the disk (of the data directory or the database) is full."""
    if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT):
        return True
    return isinstance(exc, sqlite3.OperationalError) and "full" in str(exc)


class DiskReserve:
    """A few MiB kept in the data directory, so that a full disk can still record a failure:
    whoever meets a full disk frees the reserve, then writes the job's final status. The server
    puts it back once there is room again."""

    SIZE = 8 * 2**20

    def __init__(self, data_dir: Path) -> None:
        self.path = Path(data_dir) / "reserve.bin"

    def ensure(self) -> bool:
        """Put the reserve in place if there is room for it twice over; whether it is there."""
        if self.path.exists():
            return True
        try:
            if shutil.disk_usage(self.path.parent).free < 2 * self.SIZE:
                return False
            with self.path.open("wb") as f:
                f.write(b"\0" * self.SIZE)
            return True
        except OSError:
            self.path.unlink(missing_ok=True)
            return False

    def release(self) -> None:
        self.path.unlink(missing_ok=True)
