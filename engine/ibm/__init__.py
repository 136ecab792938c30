"""Uhlmann's immersed boundary method for rigid spheres (method.md section 5).

Modules: ``kernels`` (the regularized delta function, interpolation to the markers, race-free
spreading, marker positions and forces (13), (14), (8)), ``integrals`` (the reaction on each
sphere (30), (31) and the fluid inside it (32), (33)) and ``model`` (``ParticleModel``, the
coupling (3), (4) over one RK stage).
"""

from __future__ import annotations

from pipebed.engine.ibm.integrals import internal_integrals, kept_shares, marker_moments
from pipebed.engine.ibm.kernels import (
    SLAB_WIDTH,
    Spheres,
    counting_sort,
    interpolate,
    interpolate_pair,
    marker_forces,
    marker_slabs,
    near_boundary,
    place_markers,
    refresh_ghosts,
    refresh_near_ghosts,
    roma_delta,
    slab_layout,
    sort_into_slabs,
    spread,
    wrap,
)
from pipebed.engine.ibm.model import ParticleModel, pipe_solid_masks

__all__ = [
    "SLAB_WIDTH",
    "ParticleModel",
    "Spheres",
    "internal_integrals",
    "interpolate",
    "interpolate_pair",
    "kept_shares",
    "marker_forces",
    "marker_moments",
    "marker_slabs",
    "near_boundary",
    "pipe_solid_masks",
    "place_markers",
    "refresh_ghosts",
    "refresh_near_ghosts",
    "roma_delta",
    "slab_layout",
    "counting_sort",
    "sort_into_slabs",
    "spread",
    "wrap",
]
