"""The jobs' 3D views, served through the API's own port (``/jobs/{id}/view/``).

Each view is a ``pipebed.viewer.StoreViewer``: a viser server bound to 127.0.0.1 on a free port,
never reachable from outside. The API proxies its page and its websocket behind the API's token
(``server.routes.view``). At most ``limit`` views are open at once (opening one more closes the
least recently used), a view without a browser for ``idle_s`` seconds is closed, and deleting a
job closes its view.
"""

from __future__ import annotations

import importlib
import importlib.util
import logging
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

log = logging.getLogger("pipebed.server")


@dataclass
class OpenView:
    """One open view: the viewer, its internal port, and when a browser last used it."""

    viewer: Any
    port: int
    used: float = field(default_factory=time.monotonic)
    connections: int = 0


class Viewers:
    """The viewer is optional: without viser (the ``viewer`` extra) the jobs carry no ``view``
    link."""

    def __init__(self, limit: int = 4, idle_s: float = 600.0) -> None:
        self.available = importlib.util.find_spec("viser") is not None
        self.limit, self.idle_s = limit, idle_s
        self._open: OrderedDict[str, OpenView] = OrderedDict()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._reaper: threading.Thread | None = None

    def open(self, job_id: str, store: Path) -> OpenView:
        """The job's view, started on first use; the least recently used goes if too many."""
        closing = []
        with self._lock:
            view = self._open.get(job_id)
            if view is None:
                viewer = importlib.import_module("pipebed.viewer").StoreViewer(
                    str(store), host="127.0.0.1", port=0
                )
                view = OpenView(viewer, viewer.port)
                self._open[job_id] = view
                while len(self._open) > self.limit:
                    closing.append(self._open.popitem(last=False))
                self._start_reaper()
            self._open.move_to_end(job_id)
            view.used = time.monotonic()
        for old_id, old in closing:
            log.info("closing the view of job %s (more than %d views open)", old_id, self.limit)
            old.viewer.close()
        return view

    def get(self, job_id: str) -> OpenView | None:
        with self._lock:
            return self._open.get(job_id)

    def touch(self, view: OpenView, connections: int = 0) -> None:
        with self._lock:
            view.used = time.monotonic()
            view.connections += connections

    def open_ids(self) -> list[str]:
        with self._lock:
            return list(self._open)

    def close_job(self, job_id: str) -> bool:
        """Close the view of a job (deleted, dismissed); True if one was open."""
        with self._lock:
            view = self._open.pop(job_id, None)
        if view is not None:
            view.viewer.close()
        return view is not None

    def close_idle(self, now: float | None = None) -> list[str]:
        """Close the views without a browser for ``idle_s`` seconds; their job ids."""
        now = time.monotonic() if now is None else now
        with self._lock:
            idle = [
                job_id
                for job_id, view in self._open.items()
                if view.connections <= 0 and now - view.used >= self.idle_s
            ]
            views = [self._open.pop(job_id) for job_id in idle]
        for job_id, view in zip(idle, views, strict=True):
            log.info("closing the idle view of job %s", job_id)
            view.viewer.close()
        return idle

    def _start_reaper(self) -> None:
        if self._reaper is None or not self._reaper.is_alive():
            self._stop.clear()
            self._reaper = threading.Thread(target=self._reap, name="pipebed-views", daemon=True)
            self._reaper.start()

    def _reap(self) -> None:
        period = min(30.0, max(0.5, self.idle_s / 4))
        while not self._stop.wait(period):
            try:
                self.close_idle()
            except Exception:  # the reaper must outlive a viewer that fails to close
                log.warning("closing idle views failed", exc_info=True)

    def close(self) -> None:
        self._stop.set()
        with self._lock:
            views = list(self._open.values())
            self._open.clear()
        for view in views:
            view.viewer.close()
        if self._reaper is not None:
            self._reaper.join(timeout=5)
