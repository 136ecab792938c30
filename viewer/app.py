"""3D monitor of a pipebed result store (viser).

One :class:`StoreViewer` serves one store (a local path or a store URL of the job server) on its
own viser server and port: ``pipebed view`` on the port it is given, the job server on a free
port of 127.0.0.1 that it proxies behind its token (``server.routes.view``). A path where no
store is raises ``FileNotFoundError`` at once; a store folder not written yet is waited for.

It draws the pipe (or the box walls), the particles as instanced spheres at their true size, the
bed (slow particles, none in a frame where all are at rest, and the bed surface), and a panel
with the time controls, t*, the Shields numbers, the mean streamwise velocity per species and
the cross-section concentration maps. In live mode it re-reads the store's array shapes every
``poll_interval`` seconds and shows new frames as they appear. On open the camera frames all
that is drawn, periodic images included.

Everything is drawn in units of the reference length D (the pipe diameter, or the largest
species' diameter where there is no pipe), so that the camera's clipping planes suit any scene.

``StoreViewer`` is one viser scene and its panel, whose handlers share the state of one open
store: here are the set-up, the event handlers, playback and the live follow of a growing store;
the panel's layout and reports are ``Panel`` (viewer/panel.py), the 3D scene ``SceneDrawing``
(viewer/draw.py).
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

import viser

from pipebed.viewer.draw import SceneDrawing
from pipebed.viewer.geometry import sphere_mesh
from pipebed.viewer.panel import Panel
from pipebed.viewer.reader import (
    StoreReader,
    bulk_velocity,
    domain_from_attrs,
    reference_length,
    reference_velocity,
    species_from_attrs,
)

log = logging.getLogger("pipebed.viewer")


class StoreViewer(Panel, SceneDrawing):
    """A viser server showing one result store, on its own port.

    Args:
        store: a local store path or a store URL of the job server.
        host: interface to bind.
        port: port to bind; 0 picks a free one.
        token: bearer token for a store URL (sent as an ``Authorization`` header).
        poll_interval: seconds between re-reads of the store's shapes.
        verbose: let viser print its connection messages (its start-up banner always shows).
    """

    def __init__(
        self,
        store: str | Path,
        host: str = "127.0.0.1",
        port: int = 0,
        token: str | None = None,
        poll_interval: float = 0.5,
        verbose: bool = False,
    ) -> None:
        self.reader = StoreReader(store, token)
        self.poll_interval = poll_interval
        self._configure()
        self.current = -1
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._init_drawing()
        self._series_key: tuple[int, int] = (-1, -1)
        self._stats_key: bytes = b""
        self._last_tick = time.monotonic()

        self.server = viser.ViserServer(host=host, port=port, verbose=verbose)
        self.server.scene.set_up_direction("+z")
        self.server.scene.world_axes.visible = False
        self.server.scene.configure_environment_map("studio", environment_intensity=0.25)
        self.server.scene.configure_default_lights(enabled=True, cast_shadow=False)
        self.server.gui.configure_theme(
            control_layout="floating",
            control_width="medium",
            show_share_button=False,
            titlebar_content=None,
        )
        self._sphere = sphere_mesh(2)
        self._build_gui()
        self._draw_walls()
        self._set_initial_camera()
        self._update_panel_static()
        self._on_new_frames()
        self._thread = threading.Thread(target=self._loop, name="pipebed-viewer", daemon=True)
        self._thread.start()

    def _configure(self) -> None:
        """Geometry, species and scales from the root attributes (defaults while absent)."""
        attrs = self.reader.attrs
        self.configured = bool(attrs.get("scene") or attrs.get("domain"))
        self.domain = domain_from_attrs(attrs)
        self.species = species_from_attrs(attrs)
        self.length = reference_length(self.domain, self.species)
        self.u_bulk = bulk_velocity(attrs)
        self.u_ref = reference_velocity(attrs, self.species)

    def _late_configure(self) -> None:
        """The store's attributes appeared after the viewer opened: set the scene up again."""
        with self._lock:
            self._configure()
            self.title.content = self._title()
            self.show_images.disabled = not self.domain.periodic[0]
            self.show_images.value = self.domain.periodic[0]
            self.live.value = self.reader.status != "finished"
            self._draw_walls()
            self._set_initial_camera()
            self.set_camera("Oblique")
            self._update_panel_static()

    # ----------------------------------------------------------------------------- properties
    @property
    def url(self) -> str:
        """The viewer's address (http://host:port)."""
        return f"http://{self.server.get_host()}:{self.server.get_port()}"

    @property
    def port(self) -> int:
        """The port the viewer bound."""
        return self.server.get_port()

    @property
    def n_frames(self) -> int:
        """Number of frames readable now."""
        return self.reader.n_frames

    # ----------------------------------------------------------------------------- handlers
    def _on_slider(self, event: viser.GuiEvent) -> None:
        value = int(self.frame_slider.value)
        if event.client is not None and value < self.n_frames - 1:
            self.live.value = False
        self.show_frame(value)

    def _on_camera(self, event: viser.GuiEvent) -> None:
        if event.client is not None:
            self.set_camera(str(self.camera_buttons.value), event.client)

    def _on_images_toggle(self) -> None:
        self._draw_walls()
        self.redraw()

    def _on_walls_toggle(self) -> None:
        for handle in self._wall_handles:
            handle.visible = self.show_walls.value

    def _follow(self) -> None:
        if self.live.value and self.n_frames:
            self.frame_slider.value = self.n_frames - 1

    # ----------------------------------------------------------------------------- playback
    def show_frame(self, frame: int) -> None:
        """Draw frame ``frame`` (clipped to the frames readable now)."""
        with self._lock:
            if self.n_frames == 0:
                return
            frame = int(min(max(frame, 0), self.n_frames - 1))
            pos, vel = self.reader.frame(frame)
            self.current = frame
            self.push_frame(pos, vel)
            self._update_info()

    def redraw(self) -> None:
        """Draw the current frame again (after a display setting changed)."""
        if self.current >= 0:
            self.show_frame(self.current)

    # ----------------------------------------------------------------------------- live follow
    def refresh(self) -> bool:
        """Re-read the store now; returns True if the frame count changed."""
        changed = self.reader.refresh()
        if not self.configured and self.reader.attrs:
            self._late_configure()
        if changed:
            self._on_new_frames()
        return changed

    def _on_new_frames(self) -> None:
        with self._lock:
            n = self.n_frames
            if n:
                self.frame_slider.max = max(n - 1, 1)
                self.frame_slider.disabled = n < 2
                if self.current < 0 or (self.live.value and self.current != n - 1):
                    self.frame_slider.value = n - 1 if self.live.value else 0
                    if self.current < 0:
                        self.show_frame(int(self.frame_slider.value))
            self._update_info()
            self._update_series()
            self._update_stats()

    def _loop(self) -> None:
        next_poll = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_poll:
                next_poll = now + self.poll_interval
                try:
                    if not self.refresh():
                        self._update_info()
                except Exception:  # a poller must outlive a failed read (network, half-written)
                    log.warning("reading %s failed", self.reader.location, exc_info=True)
            if (
                self.play.value
                and self.n_frames > 1
                and now - self._last_tick >= 1.0 / float(self.speed.value)
            ):
                self._last_tick = now
                nxt = (self.current + 1) % self.n_frames
                self.frame_slider.value = nxt
            self._stop.wait(0.02)

    def close(self) -> None:
        """Stop polling and the viser server."""
        self._stop.set()
        self._thread.join(timeout=5.0)
        self.server.stop()


def start_viewer(
    store: str | Path, host: str = "127.0.0.1", port: int = 0, token: str | None = None
) -> tuple[StoreViewer, str]:
    """Open a viewer of ``store`` in the background; returns it and its URL.

    Each call starts its own viser server on its own port (0 picks a free port); there is no
    token on it, so bind it to 127.0.0.1 or put it behind the job server
    (``server.views.Viewers``). Call ``viewer.close()`` to stop it.
    """
    viewer = StoreViewer(store, host=host, port=port, token=token)
    return viewer, viewer.url


def serve_store(
    store: str | Path, host: str = "127.0.0.1", port: int = 8080, token: str | None = None
) -> None:
    """Serve a viewer of ``store`` until interrupted, printing its URL (``pipebed view``)."""
    viewer, url = start_viewer(store, host=host, port=port, token=token)
    print(f"pipebed viewer of {store}: {url}", flush=True)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        viewer.close()
