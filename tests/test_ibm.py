"""Kernels of the particle IBM (method.md section 5): markers, delta kernel, interpolation,
spreading, volume fractions, one forcing stage of the particle model, and the inertia of a
released sphere (the particle model coupled to the flow through ``Simulation``)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipebed.engine import ibm
from pipebed.engine.boundary import fill_velocity_ghosts
from pipebed.engine.domain import Domain
from pipebed.engine.grid import Grid
from pipebed.engine.markers import (
    marker_count,
    marker_volume,
    retracted_radius,
    saff_kuijlaars,
)
from pipebed.engine.rigid import Particles

DX = 0.1


def _origin() -> np.ndarray:
    return np.array([Grid.offsets(c) for c in range(3)])


def _sphere_markers(centre: np.ndarray, radius: float, n: int) -> np.ndarray:
    return centre + retracted_radius(radius, DX) * saff_kuijlaars(n)


def _coords(grid: Grid, c: int) -> list[np.ndarray]:
    return np.meshgrid(*(grid.coordinates(c, a) for a in range(3)), indexing="ij")


def _spread(grid: Grid, X: np.ndarray, F: np.ndarray, dV: np.ndarray,
            serial: bool = False) -> list[np.ndarray]:
    axis, n_slabs = ibm.slab_layout(grid.shape, grid.periodic)
    if serial:
        n_slabs = 1
    order = np.empty(len(X), dtype=np.int64)
    start = np.empty(n_slabs + 1, dtype=np.int64)
    periodic = np.array(grid.periodic, dtype=np.int8)
    ibm.sort_into_slabs(X, axis, grid.dx, grid.shape[axis], int(periodic[axis]), n_slabs,
                        order, start)
    fields = [grid.zeros() for _ in range(3)]
    ibm.spread(*fields, X, F, dV, 1.0, grid.dx, _origin(), periodic, order, start)
    return fields


# ---- markers -----------------------------------------------------------------------------
def test_marker_count_rule() -> None:
    assert marker_count(20.0, 0.3) == 1183  # the paper's count, pi (20 - 0.6)^2
    # The paper's 409 for the small spheres is the rule at 12 dx, not at 10 dx (278); a scene
    # reproduces it with numerics.markers = 409.
    assert marker_count(12.0, 0.3) == 409
    assert marker_count(10.0, 0.3) == math.ceil(math.pi * 9.4**2) == 278
    assert marker_count(16.0, 0.0) == math.ceil(math.pi * 256.0)
    ratio = marker_count(40.0, 0.3) / marker_count(20.0, 0.3)
    assert ratio == pytest.approx((40 - 0.6) ** 2 / (20 - 0.6) ** 2, rel=1e-3)


@pytest.mark.parametrize("cells", [10.0, 16.0, 20.0])
def test_markers_one_spacing_apart(cells: float) -> None:
    n = marker_count(cells)
    pts = saff_kuijlaars(n)
    np.testing.assert_allclose(np.linalg.norm(pts, axis=1), 1.0, atol=1e-12)
    radius = 0.5 * cells * DX
    X = retracted_radius(radius, DX) * pts
    d2 = ((X[:, None, :] - X[None, :, :]) ** 2).sum(-1)
    np.fill_diagonal(d2, np.inf)
    spacing = np.sqrt(d2.min(axis=1))
    assert np.median(spacing) == pytest.approx(DX, rel=0.1)
    # the marker volume is the shell of thickness dx around the retracted sphere, about dx^3
    dv = marker_volume(radius, DX, n)
    r = retracted_radius(radius, DX)
    shell = 4.0 / 3.0 * math.pi * ((r + DX / 2) ** 3 - (r - DX / 2) ** 3)
    assert dv * n == pytest.approx(shell, rel=1e-12)
    assert dv == pytest.approx(DX**3, rel=0.05)


# ---- delta kernel ------------------------------------------------------------------------
def test_roma_moment_conditions() -> None:
    rng = np.random.default_rng(3)
    for s in rng.uniform(-0.5, 0.5, 50):
        r = s - np.arange(-3, 4)
        phi = np.empty_like(r)
        ibm.roma_delta(r, phi)
        assert phi.sum() == pytest.approx(1.0, abs=1e-14)
        assert (r * phi).sum() == pytest.approx(0.0, abs=1e-14)
        assert (phi**2).sum() == pytest.approx(0.5, abs=1e-14)
        assert np.count_nonzero(phi) <= 3
    phi = np.empty(3)
    ibm.roma_delta(np.array([1.5, 2.0, -1.5]), phi)
    np.testing.assert_allclose(phi, 0.0, atol=1e-15)


# ---- interpolation -----------------------------------------------------------------------
@pytest.mark.parametrize("walls", [(), ("z-", "z+")])
def test_interpolation_of_linear_field_is_exact(walls: tuple[str, ...]) -> None:
    grid = Grid((16, 14, 12), DX, walls)
    rng = np.random.default_rng(4)
    a = rng.normal(size=3)
    b = rng.normal(size=(3, 3))
    fields = []
    for c in range(3):
        x = _coords(grid, c)
        fields.append(a[c] + b[c, 0] * x[0] + b[c, 1] * x[1] + b[c, 2] * x[2])
    X = _sphere_markers(np.array([0.81, 0.72, 0.6]), 0.35, 200)
    U = np.empty_like(X)
    ibm.interpolate(*fields, X, DX, _origin(), np.array(grid.periodic, dtype=np.int8), U)
    np.testing.assert_allclose(U, a + X @ b.T, rtol=0, atol=1e-12)


# ---- spreading ---------------------------------------------------------------------------
def test_spread_conserves_force_and_torque_across_periodic_boundary() -> None:
    grid = Grid((24, 20, 16), DX)
    rng = np.random.default_rng(5)
    centre = np.array([0.05, 1.97, 0.8])  # overlapping two periodic boundaries
    X = _sphere_markers(centre, 0.4, 300)
    F = rng.normal(size=X.shape)
    dV = rng.uniform(0.5, 1.5, len(X)) * DX**3
    fields = _spread(grid, X, F, dV)
    total = np.array([f[1:-1, 1:-1, 1:-1].sum() * DX**3 for f in fields])
    expected = (F * dV[:, None]).sum(axis=0)
    np.testing.assert_allclose(total, expected, rtol=1e-12, atol=1e-14)
    # torque about the centre: grid points taken as the periodic image nearest to the centre
    L = np.array(grid.lengths)
    torque = np.zeros(3)
    for c, f in enumerate(fields):
        x = np.stack([xi[1:-1, 1:-1, 1:-1] for xi in _coords(grid, c)], axis=-1) - centre
        x -= L * np.round(x / L)
        e = np.zeros(3)
        e[c] = 1.0
        torque += np.cross(x, e * f[1:-1, 1:-1, 1:-1][..., None]).sum(axis=(0, 1, 2)) * DX**3
    expected_t = np.cross(X - centre, F * dV[:, None]).sum(axis=0)
    np.testing.assert_allclose(torque, expected_t, rtol=1e-11, atol=1e-14)


def test_parallel_spreading_matches_serial() -> None:
    """The slab colouring gives the same field as one thread spreading every marker."""
    grid = Grid((32, 16, 16), DX)
    rng = np.random.default_rng(6)
    centres = rng.uniform(0.0, 1.0, (12, 3)) * np.array(grid.lengths)
    X = np.concatenate([_sphere_markers(c, 0.3, 120) for c in centres])
    F = rng.normal(size=X.shape)
    dV = np.full(len(X), DX**3)
    parallel = _spread(grid, X, F, dV)
    serial = _spread(grid, X, F, dV, serial=True)
    for a, b in zip(parallel, serial, strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12 * np.abs(b).max())


def _direct_weights(grid: Grid, c: int, a: int, x: float, spreading: bool) -> np.ndarray:
    """delta_h along axis a of component c at every padded index, straight from ``roma_delta``:
    the nearest periodic image of each interior point (1..n) along a periodic axis; along a wall
    axis every padded index (interpolation) or the fluid points that spreading writes (1..n, or
    1..n-1 for the wall-normal component, whose index n is the wall face)."""
    n = grid.shape[a]
    idx = np.arange(n + 2)
    d = (idx + Grid.offsets(c)[a]) - x / grid.dx
    keep = np.ones(n + 2, dtype=bool)
    if grid.periodic[a]:
        d -= n * np.round(d / n)
        keep[[0, n + 1]] = False
    elif spreading:
        keep[[0, n + 1]] = False
        if c == a:
            keep[n] = False
    phi = np.empty(n + 2)
    ibm.roma_delta(d, phi)
    return np.where(keep, phi, 0.0)


@pytest.mark.parametrize("walls", [(), ("x-", "x+", "z-", "z+")])
def test_kernels_match_the_direct_formula(walls: tuple[str, ...]) -> None:
    """``interpolate`` and ``spread`` (six stencils per marker shared by the three components,
    the weights from one square root per axis) against the sums of section 5 over every grid
    point, U_c(X_l) = sum_ijk u_c[ijk] delta_h(x_c[ijk] - X_l) dx^3 and
    f_c[ijk] = sum_l F_lc delta_h(x_c[ijk] - X_l) dV_l, the kernel from ``roma_delta``, with
    markers up against the walls and across the periodic boundaries: equal to 1e-12."""
    grid = Grid((12, 10, 8), DX, walls)
    periodic = np.array(grid.periodic, dtype=np.int8)
    rng = np.random.default_rng(11)
    L = np.array(grid.lengths)
    X = rng.uniform(0.0, 1.0, (60, 3)) * L
    X[:12] = np.array([0.01, 0.995, 0.5]) * L + rng.uniform(-0.02, 0.02, (12, 3)) * DX
    fields = [rng.normal(size=grid.padded) for _ in range(3)]
    U = np.empty_like(X)
    ibm.interpolate(*fields, X, DX, _origin(), periodic, U)
    F = rng.normal(size=X.shape)
    dV = rng.uniform(0.5, 1.5, len(X)) * DX**3
    spread = _spread(grid, X, F, dV)
    for c in range(3):
        expected = np.zeros(grid.padded)
        for ml, x in enumerate(X):
            wi, wj, wk = (_direct_weights(grid, c, a, x[a], False) for a in range(3))
            assert U[ml, c] == pytest.approx(np.einsum("i,j,k,ijk", wi, wj, wk, fields[c]),
                                             rel=0, abs=1e-12)
            wi, wj, wk = (_direct_weights(grid, c, a, x[a], True) for a in range(3))
            expected += np.einsum("i,j,k->ijk", wi, wj, wk) * F[ml, c] * dV[ml] / DX**3
        np.testing.assert_allclose(spread[c], expected, rtol=0, atol=1e-12 * np.abs(expected).max())


@pytest.mark.parametrize("three_at_once", [False, True])
@pytest.mark.parametrize("walls", [(), ("y-", "y+", "z-", "z+"), ("x-", "x+", "z-", "z+")])
def test_ghost_refresh_equals_full_refill(walls: tuple[str, ...], three_at_once: bool) -> None:
    """Spreading near every boundary, then ``refresh_ghosts`` per field, or ``near_boundary`` +
    ``refresh_near_ghosts`` for the three fields (the model's path), leaves the same fields as a
    full ``fill_velocity_ghosts``; wall faces of the normal component stay zero."""
    grid = Grid((20, 16, 12), DX, walls)
    walled = np.array([not p for p in grid.periodic], dtype=np.int64)
    periodic = np.array(grid.periodic, dtype=np.int8)
    rng = np.random.default_rng(8)
    fields = [rng.normal(size=grid.padded) for _ in range(3)]
    fill_velocity_ghosts(*fields, walled)
    centres = [[0.25, 0.25, 0.25], [1.85, 1.45, 1.05], [1.0, 0.8, 0.6], [0.02, 1.58, 0.9]]
    X = np.concatenate([_sphere_markers(np.array(c), 0.25, 80) for c in centres])
    F = rng.normal(size=X.shape)
    dV = np.full(len(X), DX**3)
    axis, n_slabs = ibm.slab_layout(grid.shape, grid.periodic)
    order = np.empty(len(X), dtype=np.int64)
    start = np.empty(n_slabs + 1, dtype=np.int64)
    ibm.sort_into_slabs(X, axis, DX, grid.shape[axis], int(periodic[axis]), n_slabs, order, start)
    ibm.spread(*fields, X, F, dV, 1.0, DX, _origin(), periodic, order, start)
    if three_at_once:
        near = np.empty(len(X), dtype=np.bool_)
        ibm.near_boundary(X, DX, _origin(), np.array(grid.shape, dtype=np.int64), near)
        assert 0 < near.sum() < len(X)
        # exactly the markers whose stencil centre index leaves 3..n-2 for some component
        centre = np.floor(X[:, None, :] / DX - _origin()[None] + 0.5)
        n = np.array(grid.shape)
        np.testing.assert_array_equal(near, ((centre < 3) | (centre > n - 2)).any(axis=(1, 2)))
        ibm.refresh_near_ghosts(*fields, X, near, DX, _origin(), periodic)
    else:
        for c, f in enumerate(fields):
            ibm.refresh_ghosts(f, X, DX, _origin()[c], periodic)
    refilled = [f.copy() for f in fields]
    fill_velocity_ghosts(*refilled, walled)
    for a, b in zip(fields, refilled, strict=True):
        np.testing.assert_array_equal(a, b)


def test_wrap_is_the_periodic_modulo() -> None:
    """``wrap`` (the stencil's periodic index, a compare before the division) equals
    (i - 1) mod n + 1 for indices far outside 1..n on either side."""
    for n in (1, 2, 3, 7, 96):
        for i in range(-3 * n - 5, 3 * n + 6):
            assert ibm.wrap(i, n) == (i - 1) % n + 1


@pytest.mark.parametrize("periodic", [0, 1])
def test_slab_sort_is_the_stable_counting_sort(periodic: int) -> None:
    """``marker_slabs`` + ``counting_sort`` (``sort_into_slabs``) against numpy: the slab of
    each marker from its formula, min(cell // SLAB_WIDTH, n_slabs - 1), cell = floor(x / dx)
    wrapped (periodic) or clipped, and the markers ordered by slab, in marker order within a
    slab (a stable sort), with markers outside the box on both sides."""
    n, n_slabs, dx = 40, 10, 0.1
    rng = np.random.default_rng(5)
    X = rng.uniform(-0.7, n * dx + 0.7, (500, 3))
    order = np.empty(len(X), dtype=np.int64)
    start = np.empty(n_slabs + 1, dtype=np.int64)
    ibm.sort_into_slabs(X, 1, dx, n, periodic, n_slabs, order, start)
    cell = np.floor(X[:, 1] / dx).astype(np.int64)
    cell = cell % n if periodic else np.clip(cell, 0, n - 1)
    slab = np.minimum(cell // ibm.SLAB_WIDTH, n_slabs - 1)
    np.testing.assert_array_equal(order, np.argsort(slab, kind="stable"))
    np.testing.assert_array_equal(start, np.concatenate(([0], np.cumsum(np.bincount(
        slab, minlength=n_slabs)))))
    kept = np.empty(len(X), dtype=np.int32)
    ibm.marker_slabs(X, 1, dx, n, periodic, n_slabs, kept)
    np.testing.assert_array_equal(kept, slab)


def test_slab_colouring_separates_writes() -> None:
    """Slabs of one parity never touch the same grid plane (wrap-around included)."""
    for n in (16, 24, 30, 320):
        _, n_slabs = ibm.slab_layout((n, 8, 8), (True, True, True))
        assert n_slabs % 2 == 0 or n_slabs == 1
        planes: dict[int, set[int]] = {}
        for cell in range(n):
            s = min(cell // ibm.SLAB_WIDTH, n_slabs - 1)
            planes.setdefault(s, set()).update((cell - 1 + d) % n for d in range(4))
        for s in range(n_slabs):
            for t in range(s + 2, n_slabs, 2):
                assert not planes[s] & planes[t]


# ---- volume fractions and internal integrals --------------------------------------------
@pytest.mark.parametrize(("cells", "tol"), [(8, 0.025), (16, 0.007)])
def test_volume_fractions_sum_to_sphere_volume(cells: int, tol: float) -> None:
    dx = 1.0 / cells
    grid = Grid((2 * cells, 2 * cells, 2 * cells), dx)
    ones = [grid.zeros() + 1.0 for _ in range(3)]
    rng = np.random.default_rng(7)
    centres = 1.0 + rng.uniform(-0.5, 0.5, (6, 3)) * dx
    centres[0] = [0.02, 1.99, 1.0]  # across periodic boundaries
    radius = np.full(6, 0.5)
    mom, ang = np.empty((6, 3)), np.empty((6, 3))
    ibm.internal_integrals(*ones, centres, radius, dx, _origin(),
                           np.ones(3, dtype=np.int8), mom, ang)
    volume = 4.0 / 3.0 * math.pi * 0.125
    np.testing.assert_allclose(mom / volume, 1.0, atol=tol)
    # the spread of the estimate with the position on the grid is much smaller than its bias
    assert np.ptp(mom / volume) < 0.2 * tol


def test_internal_angular_momentum_of_rigid_rotation() -> None:
    cells = 12
    dx = 1.0 / cells
    grid = Grid((2 * cells,) * 3, dx)
    centre = np.array([[1.01, 0.97, 1.03]])
    omega = np.array([0.3, -0.5, 0.7])
    fields = []
    for c in range(3):
        x = np.stack(_coords(grid, c), axis=-1) - centre[0]
        fields.append(np.ascontiguousarray(np.cross(omega, x)[..., c]))
    mom, ang = np.empty((1, 3)), np.empty((1, 3))
    ibm.internal_integrals(*fields, centre, np.array([0.5]), dx, _origin(),
                           np.ones(3, dtype=np.int8), mom, ang)
    inertia = 8.0 / 15.0 * math.pi * 0.5**5  # INT |r_perp|^2 dV of the unit-density sphere
    np.testing.assert_allclose(ang[0], inertia * omega, rtol=0.01)
    np.testing.assert_allclose(mom[0], 0.0, atol=1e-3 * inertia)


def test_internal_integrals_match_a_direct_sum() -> None:
    """(32), (33) against a plain NumPy sum of alpha u and (x - x_c) x alpha u over every point
    (alpha from the same 8-corner level set): the kernel's runs of whole cells, its cut cells
    told apart by their nearest and farthest corner and its corners shared along a grid line
    change nothing but the rounding (1e-12). Spheres of 4 and 10 cells across, one across the
    periodic boundaries."""
    cells, dx = 24, 1.0 / 24
    grid = Grid((cells,) * 3, dx)
    rng = np.random.default_rng(3)
    fields = [rng.standard_normal(grid.zeros().shape) for _ in range(3)]
    centre = np.array([[0.51, 0.47, 0.55], [0.02, 0.97, 0.5]])
    radius = np.array([5.0 * dx, 2.0 * dx])
    mom, ang = np.empty((2, 3)), np.empty((2, 3))
    ibm.internal_integrals(*fields, centre, radius, dx, _origin(), np.ones(3, dtype=np.int8),
                           mom, ang)
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    for p in range(2):
        expected_m, expected_a = np.zeros(3), np.zeros(3)
        for c in range(3):
            r = np.stack(_coords(grid, c), axis=-1)[1:-1, 1:-1, 1:-1] - centre[p]
            r = (r + 0.5) % 1.0 - 0.5  # the image next to the sphere (unit periodic box)
            phi = np.linalg.norm(r[..., None, :] + 0.5 * dx * corners, axis=-1) - radius[p]
            alpha = np.clip(-phi, 0.0, None).sum(axis=-1) / np.abs(phi).sum(axis=-1)
            q = fields[c][1:-1, 1:-1, 1:-1] * alpha * dx**3
            expected_m[c] = q.sum()
            e = np.zeros(3)
            e[c] = 1.0
            expected_a += np.cross(r, e).reshape(-1, 3).T @ q.ravel()
        np.testing.assert_allclose(mom[p], expected_m, rtol=1e-12, atol=1e-17)
        np.testing.assert_allclose(ang[p], expected_a, rtol=1e-12, atol=1e-17)


# ---- one stage of the particle model ----------------------------------------------------
def test_stage_forces_markers_to_rigid_motion() -> None:
    """A fixed sphere in uniform flow: the forcing brings the marker velocity towards zero (the
    more so with multi-direct forcing), adds exactly -zeta dt sum F dV of momentum to the fluid,
    and the measured force points downstream."""
    grid = Grid((24, 24, 24), DX)
    residual = []
    for iterations in (1, 3):
        u, v, w = grid.zeros() + 1.0, grid.zeros(), grid.zeros()
        particles = Particles.create([[1.2, 1.2, 1.2]], radius=0.5, density=2500.0, fixed=True)
        model = ibm.ParticleModel(grid, particles, rho_f=1000.0, nu=1e-3, gravity=[0, 0, -9.81],
                                  forcing_iterations=iterations)
        before = u[1:-1, 1:-1, 1:-1].sum()
        model.stage(u, v, w, 0, 0.01)
        U = np.empty_like(model.X)
        ibm.interpolate(u, v, w, model.X, DX, _origin(), np.ones(3, dtype=np.int8), U)
        residual.append(np.abs(U).max())
        impulse = (u[1:-1, 1:-1, 1:-1].sum() - before) * DX**3
        ibm_force = (model.marker_force * model.dV[:, None]).sum(axis=0)
        assert impulse == pytest.approx(0.01 * ibm_force[0], rel=1e-10)
        assert model.hydrodynamic_force[0, 0] > 0.0
        np.testing.assert_allclose(particles.position, [[1.2, 1.2, 1.2]])
        np.testing.assert_allclose(particles.velocity, 0.0)
    assert residual[0] < 0.6
    assert residual[1] < 0.5 * residual[0]


@pytest.mark.parametrize("moved", [True, False])
def test_stage_relaxes_from_the_fields_handed_to_begin_stage(moved: bool) -> None:
    """With a slip time, one forcing iteration of ``stage`` gives the marker force (14) with the
    relaxed target, F_l = (U_from + relax (U_d - U_from) - U(X_l)) / (zeta dt), U_from the
    fields handed to ``begin_stage`` interpolated where the markers were then, U(X_l) the stage's
    fields where the particle is at ``stage``: moved in between (in place: the markers are placed
    again), or not (both fields interpolated in one pass, ``interpolate_pair``). With relax = 1
    the fields of ``begin_stage`` are not read at all (NaN there changes nothing) and the force
    is Uhlmann's, as without a slip time."""
    grid = Grid((24, 24, 24), DX)
    rng = np.random.default_rng(3)
    before = [rng.normal(size=grid.padded) for _ in range(3)]
    after = [rng.normal(size=grid.padded) for _ in range(3)]
    periodic = np.ones(3, dtype=np.int8)
    zdt = 0.01
    for slip, relax in ((0.02, 0.5), (zdt, 1.0)):
        particles = Particles.create([[1.2, 1.2, 1.2]], radius=0.5, density=2500.0,
                                     velocity=[[0.1, -0.2, 0.3]])
        model = ibm.ParticleModel(grid, particles, rho_f=1000.0, nu=1e-3, gravity=[0, 0, 0],
                                  slip_time=slip)
        handed = before if relax != 1.0 else [np.full(grid.padded, np.nan) for _ in range(3)]
        model.begin_stage(*handed)
        X_begin = model.X.copy()
        if moved:
            particles.position[0] += [0.13, -0.07, 0.05]
        X_stage = particles.position[0] + model.offset
        U_from, U = np.empty_like(X_begin), np.empty_like(X_begin)
        ibm.interpolate(*before, X_begin, DX, _origin(), periodic, U_from)
        ibm.interpolate(*after, X_stage, DX, _origin(), periodic, U)
        U_d = np.broadcast_to(particles.velocity[0], U.shape)
        if relax == 1.0:
            expected = (U_d - U) / zdt
        else:
            expected = (U_from + relax * (U_d - U_from) - U) / zdt
        model.stage(*[f.copy() for f in after], 0, zdt)
        np.testing.assert_array_equal(model.X, X_stage)
        np.testing.assert_allclose(model.marker_force, expected, rtol=1e-12,
                                   atol=1e-12 * np.abs(expected).max())


@pytest.mark.parametrize("walls", [(), ("x-", "x+", "z-", "z+")])
def test_interpolate_pair_is_two_interpolations(walls: tuple[str, ...]) -> None:
    """``interpolate_pair`` (the stencils shared by two sets of fields) gives bit for bit what
    ``interpolate`` gives for each set, markers against walls and across periodic boundaries."""
    grid = Grid((12, 10, 8), DX, walls)
    periodic = np.array(grid.periodic, dtype=np.int8)
    rng = np.random.default_rng(12)
    L = np.array(grid.lengths)
    X = rng.uniform(-0.05, 1.05, (200, 3)) * L
    first = [rng.normal(size=grid.padded) for _ in range(3)]
    second = [rng.normal(size=grid.padded) for _ in range(3)]
    A, B, A2, B2 = (np.empty_like(X) for _ in range(4))
    ibm.interpolate(*first, X, DX, _origin(), periodic, A)
    ibm.interpolate(*second, X, DX, _origin(), periodic, B)
    ibm.interpolate_pair(*first, *second, X, DX, _origin(), periodic, A2, B2)
    np.testing.assert_array_equal(A2, A)
    np.testing.assert_array_equal(B2, B)


@pytest.mark.parametrize("walls", [(), ("x-", "x+", "z-", "z+")])
def test_the_next_sphere_hints_change_no_value(walls: tuple[str, ...]) -> None:
    """With the markers' spheres (``Spheres``), ``interpolate`` and ``interpolate_pair`` hint
    the next sphere's grid lines to the cache as they go: bit for bit the values without, for
    spheres of 3 to 9 cells across against walls and across every periodic boundary (the hints
    wrap or clamp their indices into the arrays), as the model calls them."""
    grid = Grid((24, 20, 16), DX, walls)
    periodic = np.array(grid.periodic, dtype=np.int8)
    rng = np.random.default_rng(13)
    L = np.array(grid.lengths)
    centres = np.vstack([[0.01, 0.99, 0.5] * L, [0.5, 0.02, 0.98] * L,
                         rng.uniform(0.0, 1.0, (5, 3)) * L])
    radius = np.array([0.45, 0.2, 0.15, 0.3, 0.4, 0.25, 0.35])
    particles = Particles.create(centres, radius=radius, density=2500.0)
    model = ibm.ParticleModel(grid, particles, rho_f=1000.0, nu=1e-3, gravity=[0, 0, 0])
    ibm.place_markers(centres, model.owner, model.offset, model.X)
    spheres = ibm.Spheres(model.first, model.owner, np.ascontiguousarray(centres), radius)
    first = [rng.normal(size=grid.padded) for _ in range(3)]
    second = [rng.normal(size=grid.padded) for _ in range(3)]
    kept = [f.copy() for f in first + second]
    A, B, A2, B2, C = (np.empty_like(model.X) for _ in range(5))
    ibm.interpolate(*first, model.X, DX, _origin(), periodic, A)
    ibm.interpolate_pair(*first, *second, model.X, DX, _origin(), periodic, A2, B2)
    ibm.interpolate(*second, model.X, DX, _origin(), periodic, B)
    ibm.interpolate(*first, model.X, DX, _origin(), periodic, C, spheres)
    np.testing.assert_array_equal(C, A)
    A2[:], B2[:] = np.nan, np.nan
    ibm.interpolate_pair(*first, *second, model.X, DX, _origin(), periodic, A2, B2, spheres)
    np.testing.assert_array_equal(A2, A)
    np.testing.assert_array_equal(B2, B)
    for f, g in zip(first + second, kept, strict=True):
        np.testing.assert_array_equal(f, g)


def test_checkpoint_state_round_trip() -> None:
    grid = Grid((16, 16, 16), DX)
    particles = Particles.create([[0.8, 0.8, 0.8]], radius=0.3, density=1500.0)
    model = ibm.ParticleModel(grid, particles, rho_f=1000.0, nu=1e-3, gravity=[0, 0, -9.81])
    u, v, w = grid.zeros() + 0.1, grid.zeros(), grid.zeros()
    model.stage(u, v, w, 0, 0.01)
    state = model.state_arrays()
    other = ibm.ParticleModel(grid, particles.copy(), rho_f=1000.0, nu=1e-3,
                              gravity=[0, 0, -9.81])
    other.load_state(state)
    for key, value in other.state_arrays().items():
        np.testing.assert_array_equal(value, state[key])


def _reaction_check(grid: Grid, model: ibm.ParticleModel, kept_masks: list[np.ndarray],
                    centre: np.ndarray) -> None:
    """One stage of a fixed sphere in a random field: the fluid momentum and angular momentum
    (about the centre) added on the kept points equal the reaction zeta dt (30), (31) that the
    sphere receives, to round-off; and part of the stencil weight was indeed dropped."""
    rng = np.random.default_rng(3)
    fields = [rng.normal(size=grid.padded) for _ in range(3)]
    before = [f.copy() for f in fields]
    zeta_dt = 0.01
    model.stage(*fields, 0, zeta_dt)
    assert model._kept.min() < 0.5  # the stencils of some markers leave the fluid
    L = np.array(grid.lengths)
    momentum, angular = np.zeros(3), np.zeros(3)
    for c in range(3):
        df = np.where(kept_masks[c], fields[c] - before[c], 0.0)[1:-1, 1:-1, 1:-1] * DX**3
        momentum[c] = df.sum()
        x = np.stack([xi[1:-1, 1:-1, 1:-1] for xi in _coords(grid, c)], axis=-1) - centre
        periodic = np.array(grid.periodic)
        x[..., periodic] -= (L * np.round(x / L))[..., periodic]
        e = np.zeros(3)
        e[c] = 1.0
        angular += np.cross(x, e * df[..., None]).sum(axis=(0, 1, 2))
    scale = np.abs(zeta_dt * model.marker_force * model.dV[:, None]).sum()
    np.testing.assert_allclose(momentum, zeta_dt * model._ibm_force[0], rtol=0,
                               atol=1e-12 * scale)
    np.testing.assert_allclose(angular, zeta_dt * model._ibm_torque[0], rtol=0,
                               atol=1e-12 * scale * 0.5)
    # the full sum of the marker forces differs: the dropped part is not small here
    full = zeta_dt * (model.marker_force * model.dV[:, None]).sum(axis=0)
    assert np.abs(full - momentum).max() > 1e-3 * np.abs(full).max()


@pytest.mark.parametrize("iterations", [1, 2])
def test_reaction_equals_fluid_momentum_near_box_walls(iterations: int) -> None:
    """A sphere overlapping the bottom wall and touching a side wall of a box: the reaction
    counts only the kernel weight that ``spread`` writes (interior points, not the wall faces of
    the wall-normal components)."""
    grid = Grid((20, 16, 16), DX, ("y-", "y+", "z-", "z+"))
    centre = np.array([1.0, 0.45, 0.38])
    particles = Particles.create([centre], radius=0.4, density=2500.0, fixed=True)
    model = ibm.ParticleModel(grid, particles, rho_f=1000.0, nu=1e-3, gravity=[0, 0, -9.81],
                              forcing_iterations=iterations)
    kept = []
    for c in range(3):
        m = np.zeros(grid.padded, dtype=bool)
        m[1:-1, 1:-1, 1:-1] = True
        for a in (1, 2):  # walled axes: the wall faces of the wall-normal component
            if c == a:
                idx = [slice(None)] * 3
                idx[a] = grid.shape[a]
                m[tuple(idx)] = False
        kept.append(m)
    _reaction_check(grid, model, kept, centre)


def test_reaction_equals_fluid_momentum_near_pipe_wall() -> None:
    """A sphere pushed into the wall of a pipe (periodic box): the reaction counts only the
    kernel weight on the fluid points, not on those inside the wall (erased by the wall forcing
    of the next stage)."""
    from pipebed.engine.walls import PipeWall

    grid = Grid((16, 24, 24), DX)
    wall = PipeWall(grid, Domain("pipe", grid.lengths, (), 2.2))
    masks = ibm.pipe_solid_masks(wall)
    centre = np.array([0.7, 1.2 + 1.1 - 0.3, 1.25])
    particles = Particles.create([centre], radius=0.4, density=2500.0, fixed=True)
    model = ibm.ParticleModel(grid, particles, rho_f=1000.0, nu=1e-3, gravity=[0, 0, -9.81],
                              solid_masks=masks)
    kept = [np.broadcast_to(~s[None, :, :], grid.padded) for s in masks]
    _reaction_check(grid, model, kept, centre)


def test_solid_mask_shape_is_checked() -> None:
    grid = Grid((8, 8, 8), DX)
    particles = Particles.create([[0.4, 0.4, 0.4]], radius=0.2, density=2500.0)
    with pytest.raises(ValueError, match="solid_masks"):
        ibm.ParticleModel(grid, particles, rho_f=1000.0, nu=1e-3, gravity=[0, 0, 0],
                          solid_masks=[np.zeros((8, 8), dtype=bool)] * 3)


def test_kept_shares_match_spreading_on_pipe_fluid_points() -> None:
    """Markers scattered over the whole cross-section of a pipe (inside, across and beyond the
    wall): for each component, sum_l F_lc dV_l kept_lc and the first moments equal the force
    and its moment that ``spread`` puts on the fluid points (the cheap pre-check that skips the
    mask far from the wall misses no stencil)."""
    from pipebed.engine.walls import PipeWall

    grid = Grid((8, 20, 20), DX)
    wall = PipeWall(grid, Domain("pipe", grid.lengths, (), 1.7))
    particles = Particles.create([[0.4, 1.0, 1.0]], radius=0.2, density=2500.0)
    model = ibm.ParticleModel(grid, particles, rho_f=1000.0, nu=1e-3, gravity=[0, 0, 0],
                              solid_masks=ibm.pipe_solid_masks(wall))
    rng = np.random.default_rng(11)
    # the pipe (radius 0.85 about (1, 1)) fills y, z in [0.15, 1.85]: markers from inside to
    # well beyond the wall, whose stencils stay clear of the periodic seam in y and z
    X = rng.uniform([0.0, 0.16, 0.16], [0.8, 1.84, 1.84], size=(4000, 3))
    F = rng.normal(size=X.shape)
    dV = np.full(len(X), DX**3)
    kept, moment = np.empty((len(X), 3)), np.empty((len(X), 3, 3))
    ibm.kept_shares(X, DX, model._shape, model.origin, model.periodic, model._solid,
                    model._near, 1, kept, moment)
    assert kept.min() < 0.01 and kept.max() == 1.0
    fields = _spread(grid, X, F, dV)
    for c, f in enumerate(fields):
        fluid = ~model._solid[c][None, 1:-1, 1:-1]
        df = np.where(fluid, f[1:-1, 1:-1, 1:-1], 0.0) * DX**3
        np.testing.assert_allclose(df.sum(), (F[:, c] * dV * kept[:, c]).sum(), rtol=1e-12)
        # first moments along y and z (x is periodic and wraps: its moment is zero exactly)
        np.testing.assert_array_equal(moment[:, c, 0], 0.0)
        for a in (1, 2):
            xa = _coords(grid, c)[a][1:-1, 1:-1, 1:-1]
            got = (df * xa).sum()
            want = (F[:, c] * dV * (X[:, a] * kept[:, c] + moment[:, c, a])).sum()
            np.testing.assert_allclose(got, want, rtol=1e-11, atol=1e-13)


# ---- coupled: the inertia of a released sphere --------------------------------------------
def _added_mass(cells: int) -> float:
    """Effective added-mass coefficient C of a sphere of ten Cate's density ratio (1120 / 960)
    released from rest at the centre of a closed cube of side 4 d, in a nearly inviscid liquid
    (the Basset force is below 1 % over the six steps): from the acceleration a over steps
    4-6, (rho_p + C rho_f) V a = (rho_p - rho_f) V g."""
    from pipebed.engine.scene import Scene
    from pipebed.engine.simulation import Simulation

    ratio, d, side, dt = 1120.0 / 960.0, 1e-3, 4e-3, 2e-4
    sim = Simulation(Scene.model_validate({
        "name": "released", "gravity": [0.0, 0.0, -9.81],
        "domain": {"kind": "box", "size": [side] * 3,
                   "walls": ["x-", "x+", "y-", "y+", "z-", "z+"]},
        "fluid": {"density": 1000.0, "kinematic_viscosity": 1e-9},
        "species": [{"name": "s", "diameter": d, "density": 1000.0 * ratio}],
        "particles": [{"species": "s", "position": [0.5 * side] * 3}],
        "collisions": {"enabled": False},
        "numerics": {"cells_per_diameter": cells, "dt": dt},
        "run": {"steps": 100},
    }))
    w = []
    for _ in range(6):
        sim.step()
        w.append(-sim.particles.velocity[0, 2])
    a = (w[5] - w[3]) / (2.0 * dt)
    return (ratio - 1.0) * 9.81 / a - ratio


def test_released_sphere_added_mass() -> None:
    """The added mass of a sphere accelerating from rest is 1/2 rho_f V in potential flow
    (the cube raises it by less than 5 %). The IBM sphere carries more: its forcing moves the
    fluid of the kernel shell outside R with it, as if the sphere had the radius R + delta,
    delta about 0.5 dx (C = 1.5 (R_e / R)^3 - 1). Measured C = 1.18, 0.92, 0.80 at 8, 12, 16
    cells per diameter (delta = 0.53, 0.52, 0.50 dx; docs/validation_particles.md, ten Cate
    levers): first order in dx. Without the internal-fluid term rho_f dI/dt of (3) C is 2.2
    and 1.9 (delta 1.6 dx). Checked here at 8 and 12 cells."""
    c8, c12 = _added_mass(8), _added_mass(12)
    assert 0.5 < c12 < c8
    for cells, c in ((8, c8), (12, c12)):
        delta = (((c + 1.0) / 1.5) ** (1.0 / 3.0) - 1.0) * 0.5 * cells
        assert 0.35 < delta < 0.75, (cells, c, delta)
