"""Staggered grid geometry (docs/conventions.md): sizes, spacing, face and centre coordinates.

Fields carry one ghost layer per side, shape (nx + 2, ny + 2, nz + 2), interior 1..n. With
padded indices, p[i, j, k] sits at ((i - 1/2) dx, (j - 1/2) dx, (k - 1/2) dx) and component c of
the velocity sits a half cell further along its own direction c. ``dtype`` is the fields' type
(``numerics.precision``): every array of grid size the fluid step allocates takes it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

Face = str


@dataclass(frozen=True)
class Grid:
    """A uniform staggered grid on [0, Lx] x [0, Ly] x [0, Lz]."""

    shape: tuple[int, int, int]
    dx: float
    walls: tuple[Face, ...] = ()
    dtype: str = "float64"

    @property
    def lengths(self) -> tuple[float, float, float]:
        return tuple(n * self.dx for n in self.shape)  # type: ignore[return-value]

    @property
    def padded(self) -> tuple[int, int, int]:
        return tuple(n + 2 for n in self.shape)  # type: ignore[return-value]

    @property
    def n_cells(self) -> int:
        return int(np.prod(self.shape))

    @property
    def periodic(self) -> tuple[bool, bool, bool]:
        return tuple(not ({f"{a}-", f"{a}+"} & set(self.walls)) for a in "xyz")  # type: ignore

    @staticmethod
    def offsets(component: int) -> np.ndarray:
        """Position of padded index 0 of a component, in cells: -1/2 across, 0 along it."""
        off = np.full(3, -0.5)
        if component >= 0:
            off[component] = 0.0
        return off

    def coordinates(self, component: int, axis: int) -> np.ndarray:
        """Coordinates (m) along ``axis`` of the padded points of ``component`` (-1: p)."""
        n = self.shape[axis] + 2
        return (np.arange(n) + self.offsets(component)[axis]) * self.dx

    def zeros(self) -> np.ndarray:
        return np.zeros(self.padded, dtype=self.dtype)
