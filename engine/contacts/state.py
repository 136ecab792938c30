"""What the contact solver keeps between calls: the contact memory and the neighbour-search
buffers of ``ContactState``, and the ``ContactSetup`` a particle model hands to ``advance``."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipebed.engine.contacts.laws import SKIN_FRACTION, neighbour_distance
from pipebed.engine.rigid import ContactParams, Geometry, Particles


class ContactState:
    """Contact memory and neighbour-search buffers, allocated once and grown only when needed.

    Per particle i: its Verlet list ``nb_index[i, :nb_count[i]]`` and, per list slot, the pair's
    tangential spring ``nb_disp`` (3,) (zero when not in contact; in the orientation of the lower
    particle index, identical in both particles' lists); ``wall_disp`` (n, n_walls, 3) the springs
    against the plane walls and the pipe; ``ref_position`` the positions at the last list build.
    ``force`` / ``torque`` (n, 3): the contact + lubrication force and torque on each particle at
    the last sub-step (N, N m); they are also the F^{q-1} of the next sub-step's Crank-Nicolson
    average, so they belong to a checkpoint (``to_arrays`` / ``from_arrays``).
    """

    _SAVED = ("force", "torque", "nb_index", "nb_count", "nb_disp", "wall_disp", "ref_position")

    def __init__(self, skin_fraction: float = SKIN_FRACTION, capacity: int = 16) -> None:
        self.skin_fraction = float(skin_fraction)
        self.skin = 0.0
        self.valid = False
        self._allocate(0, int(capacity), 0)

    def _allocate(self, n: int, capacity: int, n_obj: int) -> None:
        self.n = n
        self.force = np.zeros((n, 3))
        self.torque = np.zeros((n, 3))
        self.nb_index = np.zeros((n, capacity), dtype=np.int32)
        self.nb_count = np.zeros(n, dtype=np.int32)
        self.nb_disp = np.zeros((n, capacity, 3))
        self.wall_disp = np.zeros((n, n_obj, 3))
        self.ref_position = np.zeros((n, 3))
        self._scratch(n, capacity)
        self.valid = False

    def _list_scratch(self, n: int, capacity: int) -> None:
        self.old_index = np.zeros((n, capacity), dtype=np.int32)
        self.old_count = np.zeros(n, dtype=np.int32)
        self.old_disp = np.zeros((n, capacity, 3))
        self.nb_need = np.zeros(n, dtype=np.int32)

    def _scratch(self, n: int, capacity: int) -> None:
        self._list_scratch(n, capacity)
        self.scratch = np.zeros((7, n, 3))
        self.moved = np.zeros(n, dtype=np.bool_)
        self.cell_of = np.zeros(n, dtype=np.int64)
        self.cell_order = np.zeros(n, dtype=np.int64)
        self.cell_start = np.zeros(2, dtype=np.int64)
        self.minv = np.zeros(n)
        self.iinv = np.zeros(n)
        self.dv = np.zeros((n, 3))
        self.dw = np.zeros((n, 3))

    @property
    def capacity(self) -> int:
        """Length of each particle's neighbour-list buffer."""
        return self.nb_index.shape[1]

    def grow(self, capacity: int) -> None:
        """Longer neighbour lists, keeping the current lists and their contact history."""
        n, old = self.nb_index.shape
        index, disp = self.nb_index, self.nb_disp
        self.nb_index = np.zeros((n, capacity), dtype=np.int32)
        self.nb_disp = np.zeros((n, capacity, 3))
        self.nb_index[:, :old] = index
        self.nb_disp[:, :old] = disp
        self._list_scratch(n, capacity)

    def prepare(self, particles: Particles, geometry: Geometry, params: ContactParams) -> None:
        """Sizes the buffers for these particles and this geometry (keeps the history when the
        sizes match), and lays out the cell grid: cells at least as wide as the largest
        neighbour distance 2 R_max + (lubrication reach) + skin."""
        n = len(particles)
        n_obj = geometry.n_walls
        if n != self.n or self.wall_disp.shape[1] != n_obj:
            self._allocate(n, self.capacity, n_obj)
        r_max = float(particles.radius.max()) if n else 0.0
        skin = self.skin_fraction * 2.0 * r_max
        if skin != self.skin:
            self.skin = skin
            self.valid = False
        reach = neighbour_distance(params, r_max, self.skin_fraction)
        ncell = np.maximum(1, np.floor(geometry.lengths / max(reach, 1e-300))).astype(np.int64)
        for a in range(3):
            if geometry.periodic[a] and n > 1 and geometry.lengths[a] < 2.0 * reach:
                raise ValueError(
                    f"periodic length {geometry.lengths[a]:.3g} m along axis {a} is shorter than "
                    f"twice the neighbour distance {reach:.3g} m"
                )
        self.ncell = ncell
        if self.cell_start.shape[0] != int(np.prod(ncell)) + 1:
            self.cell_start = np.zeros(int(np.prod(ncell)) + 1, dtype=np.int64)
        free = ~particles.fixed
        self.minv[:] = np.where(free, 1.0 / np.where(free, particles.mass, 1.0), 0.0)
        self.iinv[:] = np.where(free, 1.0 / np.where(free, particles.inertia, 1.0), 0.0)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The state as plain numpy arrays (a checkpoint): the ``_SAVED`` arrays, and the scalars
        ``skin_fraction``, ``skin`` (m) and ``valid`` (1.0: the lists fit the positions) as
        one-element arrays."""
        d = {k: getattr(self, k).copy() for k in self._SAVED}
        d["skin_fraction"] = np.array([self.skin_fraction])
        d["skin"] = np.array([self.skin])
        d["valid"] = np.array([float(self.valid)])
        return d

    @classmethod
    def from_arrays(cls, d: dict[str, np.ndarray]) -> ContactState:
        """The state saved by ``to_arrays``."""
        index = np.asarray(d["nb_index"], dtype=np.int32)
        state = cls(skin_fraction=_scalar(d["skin_fraction"]), capacity=max(index.shape[1], 1))
        n, n_obj = index.shape[0], np.asarray(d["wall_disp"]).shape[1]
        state._allocate(n, max(index.shape[1], 1), n_obj)
        for k in cls._SAVED:
            getattr(state, k)[...] = np.asarray(d[k])
        state.skin = _scalar(d["skin"])
        state.valid = bool(_scalar(d["valid"]))
        return state


def _scalar(a: np.ndarray) -> float:
    return float(np.asarray(a, dtype=np.float64).ravel()[0])


@dataclass
class ContactSetup:
    """What ``engine.contacts.advance`` needs besides the particles and the fluid increments:
    the contact history ``state``, the bounding ``geometry``, the contact ``params`` and the
    number of sub-steps per stage ``n_sub``."""

    state: ContactState
    geometry: Geometry
    params: ContactParams
    n_sub: int
