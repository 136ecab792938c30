"""The 3D monitor (viewer/), checked in real headless Chromium.

The default stores are synthetic (made-up frames, no simulation) but written through the
engine's own writer: a pipe with a bed of resting particles of two species and a layer of moving
ones above it. ``test_real_run_in_browser`` (slow) views a real tiny ``engine.run``. Set
``PIPEBED_SAVE_SCREENSHOTS=1`` to write the pipe view to docs/img/viewer_pipe.png.
"""

from __future__ import annotations

import base64
import io
import json
import os
import socket
import threading
import time
import urllib.request
from collections.abc import Iterator
from functools import partial
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from pipebed.engine import Scene
from pipebed.engine.grid import Grid
from pipebed.engine.series import MEAN_VELOCITY, series_meta, series_names
from pipebed.engine.store import ResultStore
from pipebed.server.views import Viewers
from pipebed.viewer import (
    StoreReader,
    StoreViewer,
    bed_mask,
    bed_surface,
    domain_from_attrs,
    shields_numbers,
    species_from_attrs,
    start_viewer,
)
from pipebed.viewer.geometry import CAMERA_FOV, PALETTE, VIEW_ASPECT

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
]
ROOT = Path(__file__).resolve().parents[1]

D = 5.0e-3
LENGTH = 1.0e-2
BOX = 6.0e-3
U_B = 0.1839
SCENE: dict[str, Any] = {
    "name": "viewer_test",
    "description": "synthetic bed for the viewer test",
    "gravity": [0.0, 0.0, -9.81],
    "fluid": {"density": 1000.0, "kinematic_viscosity": 1.0e-6},
    "domain": {"kind": "pipe", "diameter": D, "length": LENGTH, "box_width": BOX},
    "flow": {"bulk_velocity": U_B},
    "species": [
        {"name": "large", "diameter": 1.0e-3, "density": 2500.0, "volume_fraction": 0.15},
        {"name": "small", "diameter": 0.5e-3, "density": 2500.0, "volume_fraction": 0.04},
    ],
    "run": {"steps": 100, "output_interval": 1.36e-2},
}
SERIES = series_names(["large", "small"], particles=True)


def _place(rng: np.random.Generator, n_large: int, n_small: int) -> tuple[np.ndarray, ...]:
    """Non-overlapping random spheres in the pipe, larger first (rejection sampling)."""
    centre = np.array([BOX / 2, BOX / 2])
    pos: list[np.ndarray] = []
    rad: list[float] = []
    spec: list[int] = []
    for s, (n, d) in enumerate(((n_large, 1.0e-3), (n_small, 0.5e-3))):
        r = d / 2
        tries = 0
        while sum(1 for k in spec if k == s) < n and tries < 20000:
            tries += 1
            p = np.array([rng.uniform(0, LENGTH), *(centre + rng.uniform(-D / 2, D / 2, 2))])
            if np.linalg.norm(p[1:] - centre) > D / 2 - r:
                continue
            if pos:
                q = np.array(pos)
                dxv = q - p
                dxv[:, 0] -= LENGTH * np.round(dxv[:, 0] / LENGTH)
                if np.any(np.linalg.norm(dxv, axis=1) < np.array(rad) + r):
                    continue
            pos.append(p)
            rad.append(r)
            spec.append(s)
    return np.array(pos), 2 * np.array(rad), np.array(spec, dtype=np.int32)


def _frames(
    pos0: np.ndarray, n_frames: int, dt: float, start_at_rest: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Frames: particles in the lower third rest (the bed), those above move at 0.8 U_b
    (from the second frame on with ``start_at_rest``, as a run starts)."""
    moving = pos0[:, 2] > BOX / 2 - D / 6
    vel = np.zeros_like(pos0)
    vel[moving, 0] = 0.8 * U_B
    pos = np.empty((n_frames, *pos0.shape))
    for f in range(n_frames):
        pos[f] = pos0 + vel * f * dt
        pos[f, :, 0] %= LENGTH
    vels = np.broadcast_to(vel, pos.shape).copy()
    if start_at_rest:
        vels[:1] = 0.0
    return pos, vels


class SyntheticStore:
    """A result store written through the engine's writer (``engine.store.ResultStore``).

    The scene is validated by ``engine.Scene`` and the root attributes are the ones
    ``engine.run`` writes; the frames are made up (no simulation), so the store can grow on
    demand.
    """

    def __init__(
        self,
        path: Path,
        n_large: int = 40,
        n_small: int = 60,
        seed: int = 1,
        start_at_rest: bool = False,
    ) -> None:
        rng = np.random.default_rng(seed)
        self.path, self.start_at_rest = path, start_at_rest
        self.pos0, self.diameter, self.species = _place(rng, n_large, n_small)
        self.dt = SCENE["run"]["output_interval"]
        scene = Scene.model_validate(SCENE)
        derived = json.loads(json.dumps(scene.derived().as_dict(), default=lambda x: None))
        attrs = {
            "scene": json.loads(scene.to_json()),
            "code_version": "test",
            "models": ["fluid", "ibm", "collisions", "pipe_walls"],
            "species": [s.name for s in scene.species],
            "domain": {
                "kind": "pipe",
                "lengths": [LENGTH, BOX, BOX],
                "walls": [],
                "diameter": D,
                "centre": [BOX / 2, BOX / 2],
                "dx": BOX / 12,
            },
            "derived": derived,
        }
        names = attrs["species"]
        self.writer = ResultStore.create(
            path, attrs, Grid((20, 12, 12), BOX / 12), {s: series_meta(s, names) for s in SERIES},
            names, {"diameter": self.diameter, "species": self.species}, fields=False,
            overwrite=True)
        self.n = 0

    def append(self, count: int) -> None:
        """Append ``count`` frames."""
        pos, vel = _frames(self.pos0, self.n + count, self.dt, self.start_at_rest)
        for f in range(self.n, self.n + count):
            zeros = np.zeros_like(pos[f])
            particles = {
                "position": pos[f],
                "velocity": vel[f],
                "angular_velocity": zeros,
                "hydrodynamic_force": zeros,
            }
            series = {name: 0.0 for name in SERIES}
            for s, name in enumerate(("large", "small")):
                key = MEAN_VELOCITY.format(species=name)
                series[key] = float(vel[f, self.species == s, 0].mean()) * (0.9 + 0.02 * f)
            series["bed_height"] = 0.3 * D
            self.writer.append_frame(f * self.dt, f * self.dt * U_B / D, 100 * f, particles,
                                     series)
        self.n += count

    def write_stats(self) -> None:
        """Cross-section concentration maps (species, y, z) on a 12 x 12 grid of the box."""
        ny = 12
        y = (np.arange(ny) + 0.5) * BOX / ny
        yy, zz = np.meshgrid(y, y, indexing="ij")
        inside = (yy - BOX / 2) ** 2 + (zz - BOX / 2) ** 2 <= (D / 2) ** 2
        conc = np.stack([np.where(inside & (zz < BOX / 2 - D / 6), c, 0.0) for c in (0.5, 0.1)])
        self.writer.write_stats({"concentration": conc, "streamwise_velocity": 0.0 * conc},
                                {"averaged_frames": self.n})

    def finish(self) -> None:
        """Mark the store finished."""
        self.writer.set_attrs(status="finished")


@pytest.fixture
def finished_store(tmp_path: Path) -> SyntheticStore:
    """A finished store of 6 frames with series and statistics."""
    store = SyntheticStore(tmp_path / "run.zarr")
    store.append(6)
    store.write_stats()
    store.finish()
    return store


# --------------------------------------------------------------------------- no browser


def test_reader_and_numbers(finished_store: SyntheticStore) -> None:
    """The reader sees the frames, series and maps; the bed and Shields numbers are sensible."""
    reader = StoreReader(finished_store.path)
    assert reader.n_frames == 6
    assert reader.status == "finished"
    assert reader.n_particles == len(finished_store.diameter)
    pos, vel = reader.frame(3)
    assert pos.shape == (reader.n_particles, 3)
    assert reader.series("mean_velocity_large") is not None
    assert reader.series("no_such_series") is None
    assert reader.stats("concentration").shape == (2, 12, 12)

    attrs = reader.attrs
    domain = domain_from_attrs(attrs)
    assert domain.kind == "pipe" and domain.diameter == D
    species = species_from_attrs(attrs)
    theta = shields_numbers(attrs, species, D)
    # theta = 8 mu U_b / D / ((rho_p - rho_f) g d): 0.02 for the large spheres at this U_b.
    assert theta["large"] == pytest.approx(0.02, rel=0.01)
    assert theta["small"] == pytest.approx(0.04, rel=0.01)

    bed = bed_mask(vel[:, 0], U_B)
    assert bed.any() and not bed.all()
    surface = bed_surface(pos, 0.5 * reader.diameter, domain, 1.0e-3)
    assert surface.has_bed.any()
    # The bed of the synthetic store reaches about a third of the pipe up.
    top = surface.height[surface.has_bed].mean() - (BOX / 2 - D / 2)
    assert 0.15 * D < top < 0.6 * D


def test_missing_store_is_an_error_at_once(tmp_path: Path) -> None:
    """A path where no store is fails at once (it used to open a page that waited forever)."""
    missing = tmp_path / "no_such.zarr"
    started = time.monotonic()
    with pytest.raises(FileNotFoundError, match="no_such.zarr"):
        start_viewer(missing)
    with pytest.raises(FileNotFoundError):
        StoreReader(missing)
    assert time.monotonic() - started < 5.0


def test_store_appears_later(tmp_path: Path) -> None:
    """A viewer of a store folder that is not written yet (a job just started) waits, then sets
    the scene up and follows it."""
    path = tmp_path / "later.zarr"
    path.mkdir()
    viewer, url = start_viewer(path)
    try:
        assert url.startswith("http://127.0.0.1:")
        assert not viewer.configured and "waiting for the store" in viewer.title.content
        assert viewer.n_frames == 0 and viewer.current == -1
        assert "no frames yet" in viewer.info.content

        store = SyntheticStore(path)
        viewer.refresh()
        assert viewer.configured and viewer.domain.diameter == D
        assert "viewer_test" in viewer.title.content
        assert viewer.n_frames == 0 and "no frames yet" in viewer.info.content
        assert viewer.live.value  # the store is running

        store.append(2)
        assert viewer.refresh()
        assert viewer.n_frames == 2 and viewer.current == 1
        assert "frame 2 / 2" in viewer.info.content
    finally:
        viewer.close()


def test_particles_at_rest_at_the_start_are_not_the_bed(tmp_path: Path) -> None:
    """At t = 0 every sphere is at rest: none is marked as bed; once the flow moves them, the
    slow ones are."""
    store = SyntheticStore(tmp_path / "start.zarr", start_at_rest=True)
    store.append(3)
    store.finish()
    viewer, _ = start_viewer(store.path)
    try:
        assert viewer.current == 0
        assert viewer._bed is None and "no bed marked" in viewer.counts.content
        viewer.frame_slider.value = 2
        assert viewer._bed is not None and 0 < viewer._bed.sum() < len(viewer._bed)
        assert "in the bed" in viewer.counts.content
    finally:
        viewer.close()


def _inside_view(position: np.ndarray, look_at: np.ndarray, corners: np.ndarray) -> bool:
    """Whether every corner projects inside a camera at ``position`` looking at ``look_at``
    (z up, vertical field of view CAMERA_FOV, width VIEW_ASPECT x height)."""
    forward = (look_at - position) / np.linalg.norm(look_at - position)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    rel = corners - position
    depth = rel @ forward
    tan = np.tan(CAMERA_FOV / 2)
    return bool(
        np.all(depth > 0)
        and np.all(np.abs(rel @ up) / depth <= tan)
        and np.all(np.abs(rel @ right) / depth <= VIEW_ASPECT * tan)
    )


def test_camera_frames_the_whole_pipe(finished_store: SyntheticStore) -> None:
    """On open the camera shows all of the pipe, its periodic images included."""
    viewer, _ = start_viewer(finished_store.path)
    try:
        lo, hi = viewer.drawn_bounds()
        assert lo[0] < 0 < hi[0]  # the images of the periodic pipe are drawn
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                            for z in (lo[2], hi[2])])
        cam = viewer.server.initial_camera
        assert _inside_view(np.array(cam.position), np.array(cam.look_at), corners)
        for preset in ("Side", "End-on", "Oblique"):
            assert _inside_view(*viewer.camera_pose(preset), corners), preset
        viewer.show_images.value = False
        lo, hi = viewer.drawn_bounds()
        assert lo[0] == 0 and hi[0] == pytest.approx(LENGTH / D)
    finally:
        viewer.close()


def test_views_are_bounded_and_closed(tmp_path: Path) -> None:
    """The server's views: at most ``limit`` open (least recent closed), closed when idle or
    when their job goes, and their servers and threads with them."""
    stores = []
    for i in range(5):
        store = SyntheticStore(tmp_path / f"s{i}.zarr", n_large=5, n_small=5)
        store.append(2)
        store.finish()
        stores.append(store.path)
    before = threading.active_count()
    views = Viewers(limit=2, idle_s=3600)
    try:
        first = views.open("a", stores[0])
        per_view = threading.active_count() - before
        ports = {first.port}
        for job_id, path in zip("bcde", stores[1:], strict=True):
            ports.add(views.open(job_id, path).port)
        assert views.open_ids() == ["d", "e"]
        assert threading.active_count() - before <= 2 * per_view + 1
        assert len(ports) == 5  # a new internal port each, the old ones closed
        with pytest.raises(ConnectionRefusedError):
            socket.create_connection(("127.0.0.1", first.port), timeout=5).close()
        assert views.open("d", stores[3]).port in ports and views.open_ids() == ["e", "d"]
        assert views.close_job("e") and views.open_ids() == ["d"]
        assert not views.close_job("e")
        assert views.close_idle(time.monotonic() + 3600) == ["d"] and views.open_ids() == []
    finally:
        views.close()
    idle = Viewers(limit=2, idle_s=0.5)  # the reaper closes a view nobody watches
    try:
        idle.open("a", stores[0])
        _wait_for(lambda: idle.open_ids() == [], 10, "the idle view to close")
    finally:
        idle.close()
    _wait_for(lambda: threading.active_count() <= before, 10, "the viewers' threads to end")


def test_playback(finished_store: SyntheticStore) -> None:
    """Play advances the frames at the chosen speed and wraps around."""
    viewer, _ = start_viewer(finished_store.path)
    try:
        assert not viewer.live.value  # a finished store opens at its first frame
        assert viewer.current == 0
        viewer.speed.value = 30
        viewer.play.value = True
        seen = set()
        end = time.monotonic() + 10
        while time.monotonic() < end and len(seen) < viewer.n_frames:
            seen.add(viewer.current)
            time.sleep(0.01)
        viewer.play.value = False
        assert seen == set(range(viewer.n_frames))
    finally:
        viewer.close()


class _AuthHandler(SimpleHTTPRequestHandler):
    """Static files that answer 401 without the expected bearer token."""

    token = "secret"

    def do_GET(self) -> None:  # noqa: N802 (http.server's naming)
        if self.headers.get("Authorization") != f"Bearer {self.token}":
            self.send_error(401)
            return
        super().do_GET()

    def log_message(self, *args: Any) -> None:
        """Keep the test output quiet."""


def test_store_over_http(finished_store: SyntheticStore) -> None:
    """A store URL with a bearer token is read over HTTP (no directory listing needed)."""
    handler = partial(_AuthHandler, directory=str(finished_store.path.parent))
    httpd = ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    try:
        url = f"http://127.0.0.1:{httpd.server_address[1]}/{finished_store.path.name}"
        with pytest.raises(urllib.error.HTTPError):
            urllib.request.urlopen(f"{url}/zarr.json")
        reader = StoreReader(url, token="secret")
        assert reader.n_frames == 6
        assert reader.frame(5)[0].shape == (reader.n_particles, 3)
        assert reader.stats("concentration") is not None
        assert reader.series("no_such_series") is None  # a 404 is "not there (yet)"
    finally:
        httpd.shutdown()


# --------------------------------------------------------------------------- in Chromium


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    """One headless Chromium (software WebGL) for the module.

    Playwright gives every launch a fresh temporary profile (it refuses ``--user-data-dir``).
    """
    if not Path(CHROMIUM).exists():
        pytest.skip(f"{CHROMIUM} is not installed (apt-get install chromium)")
    sync_api = pytest.importorskip("playwright.sync_api")
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield b
        b.close()


_CANVAS_JS = """() => {
  const cs = [...document.querySelectorAll('canvas')];
  if (!cs.length) return null;
  const c = cs.reduce((a, b) => (a.width * a.height >= b.width * b.height ? a : b));
  return c.toDataURL('image/png');
}"""


def _canvas(page: Any) -> np.ndarray:
    """The 3D canvas as an RGB array (the panel is not part of it)."""
    from PIL import Image

    url = page.evaluate(_CANVAS_JS)
    assert url, "no canvas on the page"
    data = base64.b64decode(url.split(",", 1)[1])
    rgba = np.asarray(Image.open(io.BytesIO(data)).convert("RGBA"), dtype=np.float64)
    alpha = rgba[..., 3:] / 255.0
    # The page behind the canvas is white.
    return np.round(rgba[..., :3] * alpha + 255.0 * (1.0 - alpha)).astype(np.int64)


def _hue_count(img: np.ndarray, rgb: tuple[int, int, int], tol: float = 20.0) -> int:
    """Pixels of clearly saturated colour within ``tol`` degrees of the hue of ``rgb``."""

    def hue_sat(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        a = a.astype(np.float64)
        mx, mn = a.max(-1), a.min(-1)
        c = np.where(mx > mn, mx - mn, 1.0)
        r, g, b = a[..., 0], a[..., 1], a[..., 2]
        h = np.where(
            mx == r, ((g - b) / c) % 6, np.where(mx == g, (b - r) / c + 2, (r - g) / c + 4)
        )
        return 60.0 * h, (mx - mn) / np.maximum(mx, 1.0)

    h, s = hue_sat(img)
    h0, _ = hue_sat(np.array(rgb))
    dh = np.abs((h - h0 + 180.0) % 360.0 - 180.0)
    return int(np.count_nonzero((dh < tol) & (s > 0.3)))


def _wait_for(predicate: Any, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            if predicate():
                return
        except AssertionError:
            pass
        time.sleep(0.5)
    raise AssertionError(f"timed out waiting for {what}")


def _back_to(page: Any, reference: np.ndarray, other: np.ndarray, what: str) -> None:
    """Wait until the canvas is back to ``reference`` after a toggle that showed ``other``:
    at most half as far from ``reference`` as from ``other`` (software WebGL may redraw the
    whole canvas slightly differently in between, at another resolution too)."""

    def back() -> bool:
        now = _canvas(page)
        return 2 * _changed(reference, now) < _changed(other, now)

    _wait_for(back, 30, what)


def _open(browser: Any, url: str) -> Any:
    page = browser.new_page(viewport={"width": 800, "height": 500})
    page.goto(url)
    return page


def _changed(a: np.ndarray, b: np.ndarray) -> int:
    """Pixels that differ clearly between two pictures. viser lowers the canvas resolution when
    software WebGL draws slowly (and may keep it lower): two pictures of different sizes are
    compared as 4 x 4 block means on the smaller grid, the count scaled back to pixels."""
    from PIL import Image

    if a.shape == b.shape:
        return int(np.count_nonzero(np.abs(a - b).sum(-1) > 60))
    size = (min(a.shape[1], b.shape[1]) // 4, min(a.shape[0], b.shape[0]) // 4)
    a, b = (np.asarray(Image.fromarray(x.astype(np.uint8)).resize(size, Image.Resampling.BOX),
                       dtype=np.int64) for x in (a, b))
    return 16 * int(np.count_nonzero(np.abs(a - b).sum(-1) > 60))


def _stable(page: Any, timeout: float = 30.0) -> np.ndarray:
    """The canvas once two grabs 0.7 s apart agree (the client has applied its updates)."""
    end = time.monotonic() + timeout
    previous = _canvas(page)
    while time.monotonic() < end:
        time.sleep(0.7)
        current = _canvas(page)
        if _changed(previous, current) < 50:
            return current
        previous = current
    return previous


def _until_changed(page: Any, reference: np.ndarray, pixels: int, timeout: float = 30.0) -> int:
    """Wait until the canvas differs from ``reference`` in more than ``pixels`` pixels.

    Returns the number of changed pixels (the largest seen, if it never got there).
    """
    end = time.monotonic() + timeout
    best = 0
    while time.monotonic() < end:
        best = max(best, _changed(reference, _canvas(page)))
        if best > pixels:
            break
        time.sleep(0.5)
    return best


def _save_screenshot(page: Any, viewer: StoreViewer) -> None:
    """Write docs/img/viewer_pipe.png (a wide page, bed surface on) and viewer_panel.png."""
    viewer.show_surface.value = True
    page.set_viewport_size({"width": 1400, "height": 820})
    # Hide viser's "software WebGL" notice: it is about the test browser, not the view.
    page.add_style_tag(content="[class*='mantine-Notification'] { display: none !important; }")
    _stable(page)
    out = ROOT / "docs" / "img"
    out.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(out / "viewer_pipe.png"))
    page.set_viewport_size({"width": 1400, "height": 1500})
    _stable(page)
    clip = {"x": 1400 - 345, "y": 0, "width": 345, "height": 1500}
    page.screenshot(path=str(out / "viewer_panel.png"), clip=clip)
    page.set_viewport_size({"width": 800, "height": 500})
    viewer.show_surface.value = False


def test_pipe_view_in_browser(browser: Any, finished_store: SyntheticStore) -> None:
    """Particles in their species colours and the pipe are drawn; the slider moves them."""
    viewer, url = start_viewer(finished_store.path)
    page = _open(browser, url)
    try:
        viewer.show_surface.value = False
        large, small = PALETTE[0], PALETTE[1]

        def both_species() -> bool:
            img = _canvas(page)
            return _hue_count(img, large) > 200 and _hue_count(img, small) > 100

        _wait_for(both_species, 60, "both species to be drawn")
        first = _stable(page)
        if os.environ.get("PIPEBED_SAVE_SCREENSHOTS"):
            _save_screenshot(page, viewer)
            first = _stable(page)

        # The pipe: hiding it changes the picture.
        viewer.show_walls.value = False
        assert _until_changed(page, first, 2000) > 2000
        hidden = _stable(page)
        viewer.show_walls.value = True
        _back_to(page, first, hidden, "the pipe to come back")

        # The bed is marked: drawing the bed particles in full colour changes the picture, and
        # marking them again changes it back (compared with the unmarked picture: software WebGL
        # may redraw the whole canvas slightly differently in between).
        viewer.mark_bed.value = False
        assert _until_changed(page, first, 200) > 200
        unmarked = _stable(page)
        viewer.mark_bed.value = True
        assert _until_changed(page, unmarked, 200) > 200

        # The time slider: the last frame looks different from the first.
        viewer.frame_slider.value = viewer.n_frames - 1
        assert viewer.current == viewer.n_frames - 1
        assert "t* =" in viewer.info.content
        assert _until_changed(page, first, 300) > 300
        last = _stable(page)

        # The bed surface mesh is drawn when switched on.
        viewer.show_surface.value = True
        assert _until_changed(page, last, 500) > 500
        shown = _stable(page)
        viewer.show_surface.value = False
        _back_to(page, last, shown, "the surface to go")

        # Colour by streamwise speed: the moving particles turn teal (viridis at 0.8 / 1.5).
        viewer.colour_by.value = "streamwise speed"
        assert "u_x / U_b" in viewer.legend.content
        assert _until_changed(page, last, 300) > 300
        assert _hue_count(_stable(page), (33, 145, 140)) > 100

        # A camera preset button, clicked in the browser, moves this client's camera.
        before = _stable(page)
        page.get_by_role("button", name="End-on").click()
        assert _until_changed(page, before, 2000) > 2000
    finally:
        page.close()
        viewer.close()


def test_live_view_follows_growing_store(browser: Any, tmp_path: Path) -> None:
    """The live view of a store that grows shows the new frames without a reload."""
    store = SyntheticStore(tmp_path / "live.zarr", n_large=30, n_small=30)
    store.append(1)
    viewer: StoreViewer
    viewer, url = start_viewer(store.path)
    stop = threading.Event()

    def grow() -> None:
        while not stop.is_set() and store.n < 40:
            store.append(1)
            stop.wait(0.4)

    page = _open(browser, url)
    writer = threading.Thread(target=grow, daemon=True)
    try:
        assert viewer.live.value
        _wait_for(lambda: _hue_count(_canvas(page), PALETTE[0]) > 200, 60, "the first frame")
        before = _canvas(page)
        frame_before = viewer.current
        writer.start()
        _wait_for(lambda: viewer.current >= frame_before + 4, 30, "the viewer to follow")
        assert _until_changed(page, before, 200) > 200
    finally:
        stop.set()
        writer.join(timeout=5)
        page.close()
        viewer.close()


@pytest.mark.slow
def test_real_run_in_browser(browser: Any, tmp_path: Path) -> None:
    """A real tiny run of paper case 3 (coarse grid, a few steps) is drawn in both colours."""
    import tomllib

    from pipebed.engine import run

    scenes = ROOT / "scenes"
    data = tomllib.loads((scenes / "case3.toml").read_text())
    data["numerics"]["cells_per_diameter"] = 8
    data["run"] = {"steps": 4, "output_interval": data["numerics"]["dt"], "seed": 1}
    out = tmp_path / "case3.zarr"
    run(Scene.model_validate(data), out)
    viewer, url = start_viewer(out)
    page = _open(browser, url)
    try:
        assert viewer.n_frames == 5 and viewer.reader.status == "finished"
        assert "θ = 0.02" in viewer.shields.content

        def both_species() -> bool:
            img = _canvas(page)
            return _hue_count(img, PALETTE[0]) > 200 and _hue_count(img, PALETTE[1]) > 50

        _wait_for(both_species, 60, "both species of the real run to be drawn")
        # Four steps move the particles by less than a pixel: check the panel instead.
        assert viewer.current == 0 and "step 0" in viewer.info.content
        viewer.frame_slider.value = 4
        assert viewer.current == 4 and "step 4" in viewer.info.content
    finally:
        page.close()
        viewer.close()


# --------------------------------------------------------------------------- through the API


def _listening_ports(pid: int) -> set[int]:
    import psutil

    return {
        c.laddr.port
        for c in psutil.Process(pid).net_connections(kind="tcp")
        if c.status == psutil.CONN_LISTEN
    }


def test_view_through_the_api_port_behind_the_token(browser: Any, tmp_path: Path) -> None:
    """``/jobs/{id}/view`` serves the viewer through the API's own port: the token is needed
    (as ``?token=``, then a cookie), the page draws the job's spheres in Chromium, at most
    ``PIPEBED_MAX_VIEWERS`` viewers run, and a deleted job's viewer is closed."""
    import httpx
    import psutil
    from test_server import TOKEN, ServerProcess, tiny_scene, wait_for
    from websockets.exceptions import ConnectionClosed, InvalidStatus
    from websockets.sync.client import connect

    srv = ServerProcess(tmp_path / "data", token=TOKEN, workers=1,
                        env={"PIPEBED_MAX_VIEWERS": "2"}).start()
    try:
        with srv.http() as http:
            ids = [http.post("/jobs", json=tiny_scene(steps=40, name=f"view{i}")).json()["id"]
                   for i in range(3)]
            for job_id in ids:
                assert wait_for(http, job_id, lambda i: i["status"] == "successful")
        job = ids[0]
        with httpx.Client(base_url=srv.url, timeout=30) as anonymous:
            assert anonymous.get(f"/jobs/{job}/view").status_code == 401
            assert anonymous.get(f"/jobs/{job}/view/").status_code == 401
            assert anonymous.get(f"/jobs/{job}/view?token=wrong").status_code == 401
            opened = anonymous.get(f"/jobs/{job}/view", params={"token": TOKEN})
            assert opened.status_code == 307 and opened.headers["location"].endswith("/view/")
            assert "token" not in opened.headers["location"]
            cookie = opened.headers["set-cookie"]
            assert "HttpOnly" in cookie and f"Path=/jobs/{job}/view" in cookie
            anonymous.cookies.set("pipebed_token", TOKEN, path=f"/jobs/{job}/view")
            page = anonymous.get(f"/jobs/{job}/view/")
            assert page.status_code == 200 and "Viser" in page.text
        ws_url = f"ws://127.0.0.1:{srv.port}/jobs/{job}/view"
        with pytest.raises(InvalidStatus):
            connect(ws_url, subprotocols=["viser-v0"]).close()
        import viser

        protocol = f"viser-v{viser.__version__}"
        socket_ = connect(ws_url, subprotocols=[protocol],
                          additional_headers={"Cookie": f"pipebed_token={TOKEN}"})
        assert socket_.subprotocol == protocol and socket_.recv(timeout=30)

        page = browser.new_page(viewport={"width": 800, "height": 500})
        try:
            page.goto(f"{srv.url}/jobs/{ids[1]}/view?token={TOKEN}")
            assert page.url.endswith(f"/jobs/{ids[1]}/view/")
            _wait_for(lambda: _hue_count(_canvas(page), PALETTE[0]) > 200, 60,
                      "the job's spheres through the API port")
            if os.environ.get("PIPEBED_SAVE_SCREENSHOTS"):
                page.screenshot(path=str(ROOT / "docs" / "img" / "viewer_via_api.png"))
        finally:
            page.close()

        process = psutil.Process(srv.proc.pid)
        two = _listening_ports(srv.proc.pid)
        assert len(two) == 3  # the API and two viewers on 127.0.0.1
        threads = process.num_threads()
        with httpx.Client(base_url=srv.url, timeout=30, cookies={"pipebed_token": TOKEN}) as c:
            for job_id in ids[2:] + ids[:2] + ids[2:]:  # 5 more views of 3 jobs
                c.cookies.set("pipebed_token", TOKEN, path=f"/jobs/{job_id}/view")
                assert c.get(f"/jobs/{job_id}/view/").status_code == 200
            assert len(_listening_ports(srv.proc.pid)) == 3
            assert process.num_threads() <= threads + 2

            # Deleting a job closes its viewer (and its websocket); the view is gone.
            watching = connect(f"ws://127.0.0.1:{srv.port}/jobs/{ids[2]}/view",
                               subprotocols=[protocol],
                               additional_headers={"Cookie": f"pipebed_token={TOKEN}"})
            assert watching.recv(timeout=30)
            with srv.http() as http:
                assert http.delete(f"/jobs/{ids[2]}").status_code == 200
            with pytest.raises(ConnectionClosed):
                while True:
                    watching.recv(timeout=10)
            assert len(_listening_ports(srv.proc.pid)) == 2
            assert c.get(f"/jobs/{ids[2]}/view/").status_code == 409
        with pytest.raises(InvalidStatus):
            connect(f"ws://127.0.0.1:{srv.port}/jobs/{ids[2]}/view", subprotocols=[protocol],
                    additional_headers={"Cookie": f"pipebed_token={TOKEN}"}).close()
        socket_.close()
    finally:
        srv.stop()
