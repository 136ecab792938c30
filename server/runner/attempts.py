"""The attempt protocol: how a worker claims, beats, reports and finishes one attempt of a job.

A worker never needs the job database. It speaks five operations (``start``, ``heartbeat``,
``succeed``, ``fail``), each a JSON object answered by a JSON object, to an ``AttemptService``
that only the server process runs. Two channels carry them, with the same worker code on top:

* ``DatabaseChannel``: the service called in the worker's own process, on the server's database
  (local worker processes on the server's host);
* ``HttpChannel``: ``POST /internal/attempts/{job}/{attempt}/{operation}`` on the server
  (``routes/internal.py``), for Dask workers on other hosts.

Every operation is fenced by the attempt (``db/jobstore.py``): an older attempt, or a second
start of one attempt (Dask re-running a task whose worker vanished), is told that the job is not
its own.
Over HTTP each attempt proves itself with a secret of its own: an HMAC of ``job:attempt`` under
the server's key (``DATA_DIR/attempt.key``, kept across restarts so that a restarted server
still knows the attempts that run).
"""

from __future__ import annotations

import hashlib
import hmac
import json
import logging
import os
import secrets
import time
import urllib.error
import urllib.request
from abc import ABC, abstractmethod
from pathlib import Path
from typing import Any

from pipebed.server.db.jobstore import JobStore
from pipebed.server.db.records import JobStatus
from pipebed.server.files import DiskReserve, disk_full

log = logging.getLogger("pipebed.worker")

OPERATIONS = ("start", "heartbeat", "succeed", "fail")


def load_key(data_dir: Path) -> bytes:
    """The server's attempt key, made once (mode 0600) in the data directory."""
    path = Path(data_dir) / "attempt.key"
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        return bytes.fromhex(path.read_text().strip())
    key = secrets.token_bytes(32)
    with os.fdopen(fd, "w") as f:
        f.write(key.hex())
    return key


def attempt_secret(key: bytes, job_id: str, attempt: int) -> str:
    """The secret that one attempt of one job presents to the internal routes."""
    return hmac.new(key, f"{job_id}:{attempt}".encode(), hashlib.sha256).hexdigest()


class AttemptService:
    """The server side of the protocol, on the job database."""

    def __init__(self, store: JobStore, reserve_dir: Path) -> None:
        self.store, self.reserve = store, DiskReserve(reserve_dir)

    def handle(self, job_id: str, attempt: int, operation: str, body: dict[str, Any]
               ) -> dict[str, Any]:
        if operation == "start":
            job = self.store.start_attempt(job_id, attempt, int(body.get("pid") or 0))
            return {"ours": job is not None, "scene": None if job is None else job.scene}
        if operation == "heartbeat":
            ours = self.store.heartbeat(job_id, attempt, body.get("progress"))
            job = None if ours else self.store.get(job_id)
            cancelled = not ours and (job is None or job.status == JobStatus.dismissed)
            return {"ours": ours, "cancelled": cancelled}
        if operation == "succeed":
            return {"ours": self._write(self.store.succeed, job_id, attempt, body["summary"])}
        if operation == "fail":
            if body.get("disk_full"):
                self.reserve.release()
            return {"ours": self._write(self.store.fail, job_id, body["message"], attempt)}
        raise ValueError(f"no operation {operation!r}")

    def _write(self, write: Any, *args: Any) -> bool:
        """A final status; on a full disk the reserve is freed so that it can be written."""
        try:
            return write(*args)
        except Exception as exc:
            if not disk_full(exc):
                raise
            self.reserve.release()
            return write(*args)


class Channel(ABC):
    """The worker side: one attempt's operations, whatever carries them."""

    def __init__(self, job_id: str, attempt: int) -> None:
        self.job_id, self.attempt = job_id, attempt

    @abstractmethod
    def call(self, operation: str, body: dict[str, Any]) -> dict[str, Any]: ...

    def start(self, patience_s: float) -> str | None:
        """Claim the attempt: the job's scene (JSON), or None when it is not ours; tried again
        for ``patience_s`` while the server cannot be reached."""
        answer = self._patiently("start", {"pid": os.getpid()}, patience_s)
        return answer["scene"] if answer["ours"] else None

    def heartbeat(self, progress: dict[str, Any] | None) -> tuple[bool, bool]:
        """(still ours, cancelled): liveness and the latest progress."""
        answer = self.call("heartbeat", {"progress": progress})
        return answer["ours"], answer["cancelled"]

    def finish(self, operation: str, body: dict[str, Any], patience_s: float) -> bool:
        """``succeed`` or ``fail``, tried again for ``patience_s`` while the server cannot be
        reached (it may be restarting); whether the job took it."""
        return self._patiently(operation, body, patience_s)["ours"]

    def _patiently(self, operation: str, body: dict[str, Any], patience_s: float
                   ) -> dict[str, Any]:
        deadline = time.monotonic() + patience_s
        while True:
            try:
                return self.call(operation, body)
            except OSError as exc:
                if time.monotonic() > deadline:
                    raise
                log.warning("job %s: %s not recorded yet: %s", self.job_id, operation, exc)
                time.sleep(1.0)


class DatabaseChannel(Channel):
    """The service in the worker's own process (a local worker beside the server)."""

    def __init__(self, job_id: str, attempt: int, db_path: Path, reserve_dir: Path) -> None:
        super().__init__(job_id, attempt)
        self.service = AttemptService(JobStore(db_path), reserve_dir)

    def call(self, operation: str, body: dict[str, Any]) -> dict[str, Any]:
        return self.service.handle(self.job_id, self.attempt, operation, body)


class HttpChannel(Channel):
    """The server's internal routes, with the attempt's secret (a worker on another host)."""

    def __init__(self, job_id: str, attempt: int, url: str, secret: str,
                 timeout_s: float = 10.0) -> None:
        super().__init__(job_id, attempt)
        self.base = f"{url.rstrip('/')}/internal/attempts/{job_id}/{attempt}"
        self.secret, self.timeout_s = secret, timeout_s

    def call(self, operation: str, body: dict[str, Any]) -> dict[str, Any]:
        request = urllib.request.Request(
            f"{self.base}/{operation}", data=json.dumps(body).encode(), method="POST",
            headers={"Content-Type": "application/json",
                     "Authorization": f"Bearer {self.secret}"},
        )
        try:
            with urllib.request.urlopen(request, timeout=self.timeout_s) as response:
                return json.loads(response.read())
        except urllib.error.HTTPError as exc:
            if exc.code == 404:  # the job is gone: dismissed and purged
                return {"ours": False, "cancelled": True, "scene": None}
            if exc.code == 401:  # the server does not know this attempt (a new key): leave
                return {"ours": False, "cancelled": False, "scene": None}
            raise ConnectionError(f"{operation}: HTTP {exc.code} {exc.read()[:200]!r}") from exc
