"""Lagrangian markers on a sphere (method.md section 5).

Points follow Saff & Kuijlaars (1997), eqs (15), (16). The count rule puts the markers about one
grid spacing apart on the sphere retracted by ``retraction`` grid spacings (Breugem 2012):

    N_L = ceil(pi (d/dx - 2 r)^2)

(r the retraction in dx). It gives the paper's 1183 at d = 20 dx with r = 0.3. The paper's second
number, 409 "at 10 dx", does not follow its own rule: the rule gives 278 at 10 dx and 409 at 12 dx.
Use ``numerics.markers`` to force a count (e.g. 409) when reproducing the paper literally.

Each marker carries the volume of an equal share of a shell of thickness dx around the retracted
sphere of radius R_r = R - r dx (Uhlmann 2005 with the retracted radius):

    dV_l = pi dx (12 R_r^2 + dx^2) / (3 N_L)

With N_L from the rule, dV_l is within a few per cent of dx^3.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

DEFAULT_RETRACTION = 0.3
"""Marker retraction into the sphere, in grid spacings (Breugem 2012)."""


def marker_count(diameter_cells: float, retraction: float = DEFAULT_RETRACTION) -> int:
    """Markers about one spacing apart on the retracted sphere: N_L = ceil(pi (d/dx - 2 r)^2).

    ``diameter_cells`` is d/dx, ``retraction`` r in dx. The result is at least 4.
    """
    value = math.pi * (diameter_cells - 2.0 * retraction) ** 2
    return max(4, math.ceil(value - 1e-9))


def saff_kuijlaars(n: int) -> NDArray[np.float64]:
    """Unit-sphere points of Saff & Kuijlaars, shape (n, 3).

    c_k = -1 + 2 (k - 1)/(N_L - 1), theta_k = arccos(c_k)                               (15)
    phi_1 = phi_N = 0, phi_k = (phi_{k-1} + 3.6/sqrt(N_L) / sqrt(1 - c_k^2)) mod 2 pi     (16)
    """
    if n < 2:
        raise ValueError("a sphere needs at least two markers")
    k = np.arange(n, dtype=np.float64)
    c = -1.0 + 2.0 * k / (n - 1)
    theta = np.arccos(c)
    steps = np.zeros(n)
    steps[1:-1] = 3.6 / math.sqrt(n) / np.sqrt(1.0 - c[1:-1] ** 2)
    phi = np.mod(np.cumsum(steps), 2.0 * math.pi)
    phi[-1] = 0.0
    s = np.sin(theta)
    return np.column_stack((s * np.cos(phi), s * np.sin(phi), c))


def retracted_radius(radius: float, dx: float, retraction: float = DEFAULT_RETRACTION) -> float:
    """Radius of the marker sphere, R_r = R - r dx."""
    return radius - retraction * dx


def marker_volume(radius: float, dx: float, n: int,
                  retraction: float = DEFAULT_RETRACTION) -> float:
    """Marker volume dV_l = pi dx (12 R_r^2 + dx^2) / (3 N_L), R_r the retracted radius."""
    r = retracted_radius(radius, dx, retraction)
    return math.pi * dx * (12.0 * r * r + dx * dx) / (3.0 * n)
