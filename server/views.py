"""One 3D viewer per job, started on first request through ``server.viewer.start_viewer``."""

from __future__ import annotations

import importlib
import importlib.util
import threading
from pathlib import Path
from typing import Any


class Viewers:
    """The viewer is optional: without ``server/viewer.py`` the jobs carry no ``view`` link."""

    def __init__(self, host: str, token: str | None) -> None:
        self.available = importlib.util.find_spec("server.viewer") is not None
        self.host = host
        self.token = token
        self._open: dict[str, tuple[Any, str]] = {}
        self._lock = threading.Lock()

    def url(self, job_id: str, store: Path) -> str:
        with self._lock:
            if job_id not in self._open:
                viewer = importlib.import_module("server.viewer")
                self._open[job_id] = viewer.start_viewer(
                    str(store), host=self.host, port=0, token=self.token
                )
            return self._open[job_id][1]

    def close(self) -> None:
        with self._lock:
            for handle, _ in self._open.values():
                handle.close()
            self._open.clear()
