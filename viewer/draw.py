"""What the viewer draws in its 3D scene: the camera presets, the pipe or box walls, the
particles as instanced spheres (with their periodic images) and the bed surface.

``SceneDrawing`` is a part of ``StoreViewer`` (viewer/app.py): it reads the viewer's open store
(``reader``), its domain and species, and the display settings of its panel.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
import viser

from pipebed.viewer.bed import BedSurface, all_at_rest, bed_mask, bed_surface, surface_mesh
from pipebed.viewer.geometry import (
    BED_SURFACE_COLOUR,
    CAMERA_FOV,
    PIPE_COLOUR,
    FloatArray,
    bed_colour,
    box_edges,
    box_wall_meshes,
    colormap,
    fit_distance,
    pipe_mesh,
    species_colour,
)
from pipebed.viewer.reader import Domain, SpeciesInfo, StoreReader

#: Upper end of the speed colour map, in units of the reference velocity.
SPEED_RANGE = 1.5


@dataclass
class _SpeciesMeshes:
    """The batched meshes of one species: the frame itself and its periodic images."""

    members: npt.NDArray[np.int64]
    handles: dict[int, viser.BatchedMeshHandle] = field(default_factory=dict)


class SceneDrawing:
    """The 3D scene of a ``StoreViewer``: camera, walls, particles, bed surface."""

    server: viser.ViserServer
    reader: StoreReader
    domain: Domain
    species: list[SpeciesInfo]
    length: float
    u_ref: float
    show_images: viser.GuiCheckboxHandle
    show_walls: viser.GuiCheckboxHandle
    show_surface: viser.GuiCheckboxHandle
    mark_bed: viser.GuiCheckboxHandle
    bed_fraction: viser.GuiSliderHandle
    colour_by: viser.GuiDropdownHandle

    def _init_drawing(self) -> None:
        self._meshes: list[_SpeciesMeshes] = []
        self._surface_handles: list[viser.MeshHandle] = []
        self._wall_handles: list[Any] = []
        self._bed: npt.NDArray[np.bool_] | None = None
        self.surface: BedSurface | None = None

    def _scaled(self, x: npt.ArrayLike) -> np.ndarray:
        return (np.asarray(x, dtype=np.float64) / self.length).astype(np.float32)

    def _images(self) -> tuple[int, ...]:
        return (-1, 0, 1) if self.domain.periodic[0] else (0,)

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

    # ----------------------------------------------------------------------------- particles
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
