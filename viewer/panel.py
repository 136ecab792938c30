"""The viewer's panel: its layout (time controls, display settings, camera presets) and
what it reports of the open store: status and time, the Shields numbers, particle and bed
counts, the mean streamwise velocity per species (engine/series.py names it and its units) and
the cross-section concentration maps.

``Panel`` is a part of ``StoreViewer`` (viewer/app.py); the viewer wires the handlers.
"""

from __future__ import annotations

import html
from pathlib import Path

import numpy as np
import viser
import viser.uplot

from pipebed.engine.series import MEAN_VELOCITY, units
from pipebed.viewer.bed import BED_SPEED_FRACTION, concentration_image
from pipebed.viewer.draw import SPEED_RANGE
from pipebed.viewer.geometry import VIRIDIS, bed_colour
from pipebed.viewer.reader import Domain, SpeciesInfo, StoreReader, shields_numbers


def _gradient_html(vmax: float, label: str) -> str:
    stops = ", ".join(f"rgb{tuple(int(c) for c in rgb)}" for rgb in VIRIDIS)
    return (
        f"<div style='font-size:0.8em'>{html.escape(label)}"
        f"<div style='height:12px;background:linear-gradient(to right, {stops})'></div>"
        f"<div style='display:flex;justify-content:space-between'><span>0</span>"
        f"<span>{vmax / 2:.2g}</span><span>{vmax:.2g}</span></div></div>"
    )


def _swatch(colour: tuple[int, ...]) -> str:
    return (
        f"<span style='display:inline-block;width:0.9em;height:0.9em;"
        f"background:rgb{tuple(colour)};border-radius:2px'></span>"
    )


class Panel:
    """The GUI of a ``StoreViewer``: built once, updated as frames and statistics arrive."""

    server: viser.ViserServer
    reader: StoreReader
    domain: Domain
    species: list[SpeciesInfo]
    length: float
    u_bulk: float
    configured: bool
    current: int
    _bed: np.ndarray | None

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

    def _title(self) -> str:
        name = (self.reader.attrs.get("scene") or {}).get("name")
        name = name or Path(self.reader.location.rstrip("/")).name
        note = "" if self.configured else " (waiting for the store)"
        return f"**pipebed** · {html.escape(str(name))}{note}"

    # ----------------------------------------------------------------------------- reports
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
        label = "u_x / U_b" if self.u_bulk > 0 else f"u_x ({units(MEAN_VELOCITY)})"
        self.series_note.content = f"{label} per species"
        if self.series_plot is not None:
            self.series_plot.remove()
        with self._series_folder:
            self.series_plot = self.server.gui.add_uplot(
                data,
                series,
                scales={"x": {"time": False}},
                axes=(
                    {"label": series[0]["label"]},
                    {"label": label},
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
