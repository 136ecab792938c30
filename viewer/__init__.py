"""The 3D viewer of a result store (viser): ``pipebed view``, and the job server's ``/view``.

reader    the store as it grows: domain, species, frames, series, maps (local path or URL)
geometry  colours and meshes: the pipe, the box walls, the spheres
bed       the bed: resting particles, the bed surface, the cross-section maps
draw      the 3D scene: camera presets, walls, particles, bed surface
panel     the panel: layout, status, Shields numbers, series, cross-section maps
app       ``StoreViewer``: set-up, handlers, playback and live follow
"""

from pipebed.viewer.app import StoreViewer, serve_store, start_viewer
from pipebed.viewer.bed import BedSurface, bed_mask, bed_surface, surface_mesh
from pipebed.viewer.geometry import colormap
from pipebed.viewer.reader import (
    Domain,
    SpeciesInfo,
    StoreReader,
    domain_from_attrs,
    reference_length,
    shields_numbers,
    species_from_attrs,
)

__all__ = [
    "BedSurface",
    "Domain",
    "SpeciesInfo",
    "StoreReader",
    "StoreViewer",
    "bed_mask",
    "bed_surface",
    "colormap",
    "domain_from_attrs",
    "reference_length",
    "serve_store",
    "shields_numbers",
    "species_from_attrs",
    "start_viewer",
    "surface_mesh",
]
