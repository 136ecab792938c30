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

The module is longer than the others of the viewer: ``StoreViewer`` is one viser scene and its
panel, whose handlers share the state of one open store.
"""

from __future__ import annotations

import html
import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import viser
import viser.uplot

from pipebed.engine.series import MEAN_VELOCITY
from pipebed.viewer.bed import (
    BED_SPEED_FRACTION,
    BedSurface,
    all_at_rest,
    bed_mask,
    bed_surface,
    concentration_image,
    surface_mesh,
)
from pipebed.viewer.geometry import (
    BED_SURFACE_COLOUR,
    CAMERA_FOV,
    PIPE_COLOUR,
    VIRIDIS,
    FloatArray,
    bed_colour,
    box_edges,
    box_wall_meshes,
    colormap,
    fit_distance,
    pipe_mesh,
    species_colour,
    sphere_mesh,
)
from pipebed.viewer.reader import (
    StoreReader,
    bulk_velocity,
    domain_from_attrs,
    reference_length,
    reference_velocity,
    shields_numbers,
    species_from_attrs,
)

log = logging.getLogger("pipebed.viewer")


#: Upper end of the speed colour map, in units of the reference velocity.
SPEED_RANGE = 1.5


def _gradient_html(vmax: float, label: str) -> str:
    stops = ", ".join(f"rgb{tuple(int(c) for c in rgb)}" for rgb in VIRIDIS)
    return (
        f"<div style='font-size:0.8em'>{html.escape(label)}"
        f"<div style='height:12px;background:linear-gradient(to right, {stops})'></div>"
        f"<div style='display:flex;justify-content:space-between'><span>0</span>"
        f"<span>{vmax / 2:.2g}</span><span>{vmax:.2g}</span></div></div>"
    )


@dataclass
class _SpeciesMeshes:
    """The batched meshes of one species: the frame itself and its periodic images."""

    members: npt.NDArray[np.int64]
    handles: dict[int, viser.BatchedMeshHandle] = field(default_factory=dict)


class StoreViewer:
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
        self._meshes: list[_SpeciesMeshes] = []
        self._surface_handles: list[viser.MeshHandle] = []
        self._wall_handles: list[Any] = []
        self._bed: npt.NDArray[np.bool_] | None = None
        self.surface: BedSurface | None = None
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

    def _scaled(self, x: npt.ArrayLike) -> np.ndarray:
        return (np.asarray(x, dtype=np.float64) / self.length).astype(np.float32)

    def _images(self) -> tuple[int, ...]:
        return (-1, 0, 1) if self.domain.periodic[0] else (0,)

    # ----------------------------------------------------------------------------- GUI
    def _build_gui(self) -> None:
        gui = self.server.gui
        self.title = gui.add_markdown(self._title())
        self.info = gui.add_html("")
        with gui.add_folder("Time"):
            self.frame_slider = gui.add_slider(
                "Frame", min=0, max=1, step=1, initial_value=0, disabled=True
            )
            self.play = gui.add_checkbox("Play", initial_value=False)
            self.speed = gui.add_slider("Frames / s", min=1, max=30, step=1, initial_value=5)
            self.live = gui.add_checkbox(
                "Live (follow the run)", initial_value=self.reader.status != "finished"
            )
        with gui.add_folder("Display"):
            self.colour_by = gui.add_dropdown(
                "Colour by", ("species", "streamwise speed"), initial_value="species"
            )
            self.mark_bed = gui.add_checkbox("Mark bed particles", initial_value=True)
            self.bed_fraction = gui.add_slider(
                "Bed: |u_x| / U_ref <",
                min=0.01,
                max=0.5,
                step=0.01,
                initial_value=BED_SPEED_FRACTION,
            )
            self.show_surface = gui.add_checkbox("Bed surface", initial_value=True)
            self.show_images = gui.add_checkbox(
                "Periodic images",
                initial_value=self.domain.periodic[0],
                disabled=not self.domain.periodic[0],
            )
            self.show_walls = gui.add_checkbox("Pipe / walls", initial_value=True)
            self.legend = gui.add_html("")
        with gui.add_folder("Camera"):
            self.camera_buttons = gui.add_button_group("View", ("Side", "End-on", "Oblique"))
        with gui.add_folder("Numbers"):
            self.shields = gui.add_html("")
            self.counts = gui.add_html("")
        self._series_folder = gui.add_folder("Mean streamwise velocity")
        with self._series_folder:
            self.series_note = gui.add_markdown("*no series yet*")
            self.series_plot: viser.GuiUplotHandle | None = None
        with gui.add_folder("Cross-section concentration"):
            self.stats_note = gui.add_markdown("*no statistics yet*")
            self._stats_folder = gui.add_folder("maps")
            self.stats_images: list[viser.GuiImageHandle] = []

        self.frame_slider.on_update(self._on_slider)
        for handle in (self.colour_by, self.mark_bed, self.bed_fraction, self.show_surface):
            handle.on_update(lambda _: self.redraw())
        self.colour_by.on_update(lambda _: self._update_legend())
        self.show_images.on_update(lambda _: self._on_images_toggle())
        self.show_walls.on_update(lambda _: self._on_walls_toggle())
        self.camera_buttons.on_click(self._on_camera)
        self.live.on_update(lambda _: self._follow())

    def _title(self) -> str:
        name = (self.reader.attrs.get("scene") or {}).get("name")
        name = name or Path(self.reader.location.rstrip("/")).name
        note = "" if self.configured else " (waiting for the store)"
        return f"**pipebed** · {html.escape(str(name))}{note}"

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

    # ----------------------------------------------------------------------------- camera
    def drawn_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper corners of what is drawn (in D): the domain, with its periodic
        images along x when they are shown."""
        lengths = np.asarray(self.domain.lengths) / self.length
        lo, hi = np.zeros(3), lengths.copy()
        if self.domain.periodic[0] and self.show_images.value:
            lo[0], hi[0] = -lengths[0], 2.0 * lengths[0]
        return lo, hi

    def camera_pose(self, preset: str) -> tuple[np.ndarray, np.ndarray]:
        """(position, look_at) of a camera preset: ``Side``, ``End-on`` or ``Oblique``.

        The camera looks at the centre of what is drawn from the preset's direction, at the
        distance where all of it fits in the view (``fit_distance``): the whole pipe, periodic
        images included, on open.
        """
        lo, hi = self.drawn_bounds()
        centre = 0.5 * (lo + hi)
        centre[1:] = np.asarray(self.domain.centre) / self.length
        direction = {
            "Side": np.array([0.0, -1.0, 0.0]),
            "End-on": np.array([-1.0, 0.0, 0.0]),
        }.get(preset, np.array([-0.35, -0.85, 0.45]))
        direction = direction / np.linalg.norm(direction)
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                            for z in (lo[2], hi[2])])
        dist = fit_distance(corners, centre, direction)
        return centre + dist * direction, centre

    def set_camera(self, preset: str, client: viser.ClientHandle | None = None) -> None:
        """Move one client's camera (or every client's) to a preset."""
        pos, look = self.camera_pose(preset)
        clients = [client] if client is not None else list(self.server.get_clients().values())
        for c in clients:
            with c.atomic():
                c.camera.up_direction = (0.0, 0.0, 1.0)
                c.camera.look_at = look
                c.camera.position = pos

    def _set_initial_camera(self) -> None:
        pos, look = self.camera_pose("Oblique")
        cam = self.server.initial_camera
        cam.up = (0.0, 0.0, 1.0)
        cam.look_at = tuple(look)
        cam.position = tuple(pos)
        cam.fov = CAMERA_FOV
        cam.near = 0.01
        cam.far = 100.0 * float(max(self.domain.lengths) / self.length)

    # ----------------------------------------------------------------------------- walls
    def _draw_walls(self) -> None:
        scene = self.server.scene
        for handle in self._wall_handles:
            handle.remove()
        self._wall_handles = []
        lx = float(self.domain.lengths[0]) / self.length
        shifts = self._images() if self.show_images.value else (0,)
        visible = self.show_walls.value
        if self.domain.kind == "pipe" and self.domain.diameter is not None:
            verts, faces = pipe_mesh(
                lx, 0.5 * self.domain.diameter / self.length,
                np.asarray(self.domain.centre) / self.length,
            )
            for k in shifts:
                self._wall_handles.append(
                    scene.add_mesh_simple(
                        f"/walls/pipe{k:+d}",
                        verts,
                        faces,
                        color=PIPE_COLOUR,
                        opacity=0.3,
                        side="back",
                        cast_shadow=False,
                        receive_shadow=False,
                        position=(k * lx, 0.0, 0.0),
                        visible=visible,
                    )
                )
            ring = verts[: len(verts) // 2]
            segs = np.stack([ring, np.roll(ring, -1, axis=0)], axis=1)
            # Rings at both ends of the period (x = 0 and x = L).
            ends = np.concatenate(
                [segs + np.array([x, 0.0, 0.0], dtype=np.float32) for x in (0.0, lx)]
            )
            self._wall_handles.append(
                scene.add_line_segments(
                    "/walls/ends",
                    ends,
                    colors=(90, 110, 140),
                    thickness=1.5,
                    thickness_units="screen",
                    visible=visible,
                )
            )
        else:
            lengths = np.asarray(self.domain.lengths) / self.length
            for k in shifts:
                if self.domain.kind == "box":
                    for n, (verts, faces) in enumerate(box_wall_meshes(lengths, self.domain.walls)):
                        self._wall_handles.append(
                            scene.add_mesh_simple(
                                f"/walls/box{k:+d}/{n}",
                                verts,
                                faces,
                                color=PIPE_COLOUR,
                                opacity=0.18,
                                side="double",
                                cast_shadow=False,
                                receive_shadow=False,
                                position=(k * lx, 0.0, 0.0),
                                visible=visible,
                            )
                        )
                self._wall_handles.append(
                    scene.add_line_segments(
                        f"/walls/edges{k:+d}",
                        box_edges(lengths),
                        colors=(90, 110, 140),
                        thickness=1.0 if k else 1.5,
                        thickness_units="screen",
                        position=(k * lx, 0.0, 0.0),
                        visible=visible,
                    )
                )

    # ----------------------------------------------------------------------------- frames
    def _ensure_meshes(self) -> None:
        if self._meshes or self.reader.n_particles == 0:
            return
        ids = self.reader.species_id
        for s in range(max(len(self.species), int(ids.max()) + 1)):
            self._meshes.append(_SpeciesMeshes(members=np.flatnonzero(ids == s)))

    def _colours(self, s: int, vel: FloatArray, bed: np.ndarray) -> np.ndarray:
        n = len(vel)
        if self.colour_by.value == "streamwise speed":
            return colormap(vel[:, 0] / self.u_ref, 0.0, SPEED_RANGE)
        base = np.tile(np.asarray(species_colour(s), dtype=np.float64), (n, 1))
        if self.mark_bed.value:
            base[bed] = bed_colour(species_colour(s))
        return base.astype(np.uint8)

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

    def push_frame(self, pos: FloatArray, vel: FloatArray) -> None:
        """Send a frame's particles (and bed surface) to the clients."""
        self._ensure_meshes()
        scene = self.server.scene
        lx = float(self.domain.lengths[0]) / self.length
        if all_at_rest(vel):
            bed = np.zeros(len(vel), dtype=bool)
            self._bed = None
        else:
            bed = bed_mask(vel[:, 0], self.u_ref, float(self.bed_fraction.value))
            self._bed = bed
        shifts = self._images() if self.show_images.value else (0,)
        radii = 0.5 * self.reader.diameter
        with self.server.atomic():
            for s, meshes in enumerate(self._meshes):
                m = meshes.members
                if len(m) == 0:
                    continue
                p = self._scaled(pos[m])
                colours = self._colours(s, vel[m], bed[m])
                for k in self._images():
                    handle = meshes.handles.get(k)
                    visible = k in shifts
                    if handle is None:
                        if not visible:
                            continue
                        meshes.handles[k] = scene.add_batched_meshes_simple(
                            f"/particles/{s}/image{k:+d}",
                            *self._sphere,
                            batched_wxyzs=np.tile(
                                np.array([1.0, 0.0, 0.0, 0.0], dtype=np.float32), (len(m), 1)
                            ),
                            batched_positions=p,
                            batched_scales=self._scaled(radii[m]),
                            batched_colors=colours,
                            position=(k * lx, 0.0, 0.0),
                            cast_shadow=False,
                            receive_shadow=False,
                        )
                        continue
                    handle.visible = visible
                    if visible:
                        handle.batched_positions = p
                        handle.batched_colors = colours
            self._push_surface(pos, radii, shifts)

    def _push_surface(self, pos: FloatArray, radii: FloatArray, shifts: tuple[int, ...]) -> None:
        scene = self.server.scene
        for handle in self._surface_handles:
            handle.remove()
        self._surface_handles = []
        if not self.show_surface.value or len(pos) == 0:
            return
        d_ref = 2.0 * float(np.max(radii))
        surface = bed_surface(pos, radii, self.domain, d_ref)
        self.surface = surface
        period = float(self.domain.lengths[0]) if self.domain.periodic[0] else None
        verts, faces = surface_mesh(surface, period)
        lx = float(self.domain.lengths[0]) / self.length
        if len(faces) == 0:
            return
        for k in shifts:
            self._surface_handles.append(
                scene.add_mesh_simple(
                    f"/bed/surface{k:+d}",
                    self._scaled(verts),
                    faces,
                    color=BED_SURFACE_COLOUR,
                    opacity=0.4,
                    side="double",
                    cast_shadow=False,
                    receive_shadow=False,
                    position=(k * lx, 0.0, 0.0),
                )
            )

    # ----------------------------------------------------------------------------- panel
    def _update_panel_static(self) -> None:
        theta = shields_numbers(self.reader.attrs, self.species, self.length)
        rows = "".join(
            f"<tr><td>{_swatch(s.colour)} {html.escape(s.name)}</td>"
            f"<td>d = {s.diameter * 1e3:.3g} mm</td>"
            f"<td>θ = {theta[s.name]:.3g}</td></tr>"
            if s.name in theta
            else f"<tr><td>{_swatch(s.colour)} {html.escape(s.name)}</td>"
            f"<td>d = {s.diameter * 1e3:.3g} mm</td><td>θ: –</td></tr>"
            for s in self.species
        )
        ub = f"U_b = {self.u_bulk:.4g} m/s" if self.u_bulk > 0 else "no flow"
        self.shields.content = (
            f"<div style='font-size:0.85em'><b>Shields numbers</b> ({ub}, D = "
            f"{self.length * 1e3:.4g} mm)<table>{rows}</table></div>"
        )
        self._update_legend()

    def _update_legend(self) -> None:
        if self.colour_by.value == "streamwise speed":
            label = "u_x / U_b" if self.u_bulk > 0 else "u_x / U_ref"
            self.legend.content = _gradient_html(SPEED_RANGE, label)
            return
        items = "".join(
            f"<div>{_swatch(s.colour)} {html.escape(s.name)} &nbsp; "
            f"{_swatch(tuple(int(c) for c in bed_colour(s.colour)))} bed</div>"
            for s in self.species
        )
        self.legend.content = f"<div style='font-size:0.85em'>{items}</div>"

    def t_star(self, t: float) -> float:
        """t U_b / D (or t itself without a flow)."""
        return t * self.u_bulk / self.length if self.u_bulk > 0 else t

    def _update_info(self) -> None:
        n = self.n_frames
        status = self.reader.status or "unknown"
        if n == 0 or self.current < 0:
            self.info.content = (
                f"<div style='font-size:0.9em'>status: {status}<br>no frames yet</div>"
            )
            return
        t = self.reader.time(self.current)
        step = self.reader.step(self.current)
        tlabel = f"t* = {self.t_star(t):.2f}" if self.u_bulk > 0 else f"t = {t:.4g} s"
        steplabel = f" · step {step}" if step is not None else ""
        self.info.content = (
            f"<div style='font-size:0.9em'><b>{tlabel}</b>{steplabel}<br>"
            f"frame {self.current + 1} / {n} · t = {t:.4g} s · status: {status}</div>"
        )
        bed = self._bed
        ids = self.reader.species_id
        if bed is not None and len(ids) != len(bed):
            return
        rows = "".join(
            f"<tr><td>{_swatch(s.colour)} {html.escape(s.name)}</td>"
            f"<td>{int(np.sum(ids == s.index))} particles</td>"
            + (
                f"<td>{int(np.sum(bed[ids == s.index]))} in the bed</td></tr>"
                if bed is not None
                else "<td>all at rest: no bed marked</td></tr>"
            )
            for s in self.species
        )
        self.counts.content = f"<div style='font-size:0.85em'><table>{rows}</table></div>"

    def _update_series(self) -> None:
        times = self.reader.times()
        curves = []
        for s in self.species:
            u = self.reader.series(MEAN_VELOCITY.format(species=s.name))
            if u is not None:
                curves.append((s, u))
        n = min([len(times)] + [len(u) for _, u in curves]) if curves else 0
        key = (n, len(curves))
        if key == self._series_key:
            return
        self._series_key = key
        if n < 2:
            return
        scale = self.u_bulk if self.u_bulk > 0 else 1.0
        x = np.array([self.t_star(t) for t in times[:n]])
        data = (x, *[u[:n] / scale for _, u in curves])
        if self.series_plot is not None and len(self.series_plot.data) == len(data):
            self.series_plot.data = data
            return
        series = (
            viser.uplot.Series(label="t*" if self.u_bulk > 0 else "t (s)"),
            *[
                viser.uplot.Series(label=s.name, stroke=f"rgb{s.colour}", width=2)
                for s, _ in curves
            ],
        )
        self.series_note.content = "u_x / U_b per species" if self.u_bulk > 0 else "u_x (m/s)"
        if self.series_plot is not None:
            self.series_plot.remove()
        with self._series_folder:
            self.series_plot = self.server.gui.add_uplot(
                data,
                series,
                scales={"x": {"time": False}},
                axes=(
                    {"label": series[0]["label"]},
                    {"label": "u_x / U_b" if self.u_bulk > 0 else "u_x (m/s)"},
                ),
                aspect=1.6,
            )

    def _update_stats(self) -> None:
        conc = self.reader.stats("concentration")
        if conc is None or conc.ndim != 3:
            return
        key = conc.tobytes()
        if key == self._stats_key:
            return
        self._stats_key = key
        vmax = max(float(np.nanmax(conc)), 1e-6)
        mask = None
        if self.domain.kind == "pipe" and self.domain.diameter:
            # Cell-centre coordinates: stored, or those of a uniform grid over the box.
            coords = []
            for axis, name in ((1, "y"), (2, "z")):
                c = self.reader.stats(name)
                n = conc.shape[axis]
                if c is None or len(c) != n:
                    c = (np.arange(n) + 0.5) * self.domain.lengths[axis] / n
                coords.append(c)
            yc, zc = self.domain.centre
            r2 = (0.5 * self.domain.diameter) ** 2
            mask = (coords[0][:, None] - yc) ** 2 + (coords[1][None, :] - zc) ** 2 <= r2
        self.stats_note.content = (
            f"solid volume fraction, y →, z ↑ (0 … {vmax:.2f}){_gradient_html(vmax, '')}"
        )
        images = [
            concentration_image(np.nan_to_num(conc[s]), vmax, mask=mask)
            for s in range(conc.shape[0])
        ]
        if len(images) != len(self.stats_images):
            for handle in self.stats_images:
                handle.remove()
            names = [s.name for s in self.species]
            with self._stats_folder:
                self.stats_images = [
                    self.server.gui.add_image(
                        img, label=names[i] if i < len(names) else str(i), format="png"
                    )
                    for i, img in enumerate(images)
                ]
            return
        for handle, img in zip(self.stats_images, images, strict=True):
            handle.image = img

    # ----------------------------------------------------------------------------- polling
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


def _swatch(colour: tuple[int, ...]) -> str:
    return (
        f"<span style='display:inline-block;width:0.9em;height:0.9em;"
        f"background:rgb{tuple(colour)};border-radius:2px'></span>"
    )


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
