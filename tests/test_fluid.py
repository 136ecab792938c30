"""The fluid solver against analytic solutions (shared/reference/validation.md, Fluid)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipebed.engine.boundary import fill_velocity_ghosts
from pipebed.engine.flowrate import add_uniform
from pipebed.engine.fluid import RowExtent
from pipebed.engine.reference import (
    fitted_order,
    pipe_profile_error,
    plane_channel,
    poiseuille_pipe,
    taylor_green,
)
from pipebed.engine.scene import Scene
from pipebed.engine.simulation import Simulation
from pipebed.engine.walls import force_wall


def test_taylor_green_spatial_order_and_divergence():
    """Second order in space (2 +- 0.2 over three grids); |div u| dx / U < 1e-12 after every
    projection."""
    nu, t_end = 1.0, 0.1
    dt = 0.05 * (2.0 * math.pi / 32) ** 2 / nu  # small: the time error stays far below
    runs = [taylor_green(n, nu, t_end, dt) for n in (8, 16, 32)]
    for r in runs:
        assert r.max_divergence < 1e-12, f"divergence {r.max_divergence:.2e} at dx={r.dx}"
    order = fitted_order([r.dx for r in runs], [r.error for r in runs])
    assert abs(order - 2.0) <= 0.2, f"spatial order {order:.2f}"


def test_taylor_green_time_order():
    """RK3 with the SMAC split: the time error against a fine-dt run falls at least 4x per
    halving of dt (measured: 8x, third order; docs/validation.md)."""
    nu, n, t_end = 1.0, 16, 0.2
    dx = 2.0 * math.pi / n
    ref = taylor_green(n, nu, t_end, 0.005 * dx * dx).u
    dts = [f * dx * dx for f in (0.12, 0.06, 0.03)]
    errs = [float(np.abs(taylor_green(n, nu, t_end, dt).u - ref).max()) for dt in dts]
    order = fitted_order(dts, errs)
    assert order >= 2.0, f"time order {order:.2f}, errors {errs}"


def test_poiseuille_pipe_order_pressure_gradient_and_flow_rate(scenes_dir):
    """The wall not aligned with the grid; D/dx = 20, 30, 40; from a plug to the steady state."""
    base = Scene.from_file(scenes_dir / "poiseuille.toml")
    runs = [poiseuille_pipe(base, c) for c in (20, 30, 40)]
    order = fitted_order([1.0 / r.cells_per_diameter for r in runs], [r.l2_error for r in runs])
    assert order >= 1.5, f"pipe order {order:.2f}, L2 errors {[r.l2_error for r in runs]}"
    finest = runs[-1]
    assert abs(finest.pressure_gradient_ratio - 1.0) < 0.02, finest
    assert abs(finest.flow_rate_error) < 1e-10


def test_scene_file_poiseuille_runs_as_written(scenes_dir):
    """The contract's scene at its own resolution (D/dx = 40) for a few steps."""
    scene = Scene.from_file(scenes_dir / "poiseuille.toml", ["run.steps=20"])
    sim = Simulation(scene)
    sim.run_steps(20)
    assert abs(sim.flow_rate() / (0.2 * math.pi * 2.5e-3**2) - 1.0) < 1e-10
    assert pipe_profile_error(sim) < 0.01


@pytest.mark.parametrize("axis", ["y", "z"])
def test_plane_channel(axis):
    """Walls at the two faces of one axis (on cell faces, mirrored ghosts): order >= 1.5 over
    H/dx = 8, 16, 32, pressure gradient within 2 % of 12 mu U_b / H^2, flow rate to 1e-10."""
    runs = [plane_channel(axis, c) for c in (8, 16, 32)]
    order = fitted_order([1.0 / r.cells for r in runs], [r.l2_error for r in runs])
    assert order >= 1.5, f"channel order {order:.2f}, errors {[r.l2_error for r in runs]}"
    assert abs(runs[-1].pressure_gradient_ratio - 1.0) < 0.02, runs[-1]
    assert abs(runs[-1].flow_rate_error) < 1e-10


@pytest.mark.parametrize("walls", [(), ("y-", "y+"), ("y-", "y+", "z-", "z+"),
                                   ("x-", "x+", "y-", "y+", "z-", "z+")])
def test_line_solver_matches_the_transforms_and_projects_to_round_off(walls):
    """The y-z transforms (DCT-II on walled, FFT on periodic axes) with tridiagonal lines along
    x (cyclic when x is periodic) give the all-axes transform solver's phi to round-off, and
    the projected field is divergence-free."""
    from pipebed.engine.boundary import fill_velocity_ghosts
    from pipebed.engine.grid import Grid
    from pipebed.engine.pressure import PoissonSolver, divergence

    grid = Grid((40, 24, 20), 0.1, walls)
    rng = np.random.default_rng(5)
    rhs = rng.standard_normal(grid.shape)
    rhs -= rhs.mean()
    lines, transforms = PoissonSolver(grid), PoissonSolver(grid, lines=False)
    assert lines.lines and not transforms.lines
    phi = lines.solve(rhs)
    np.testing.assert_allclose(phi, transforms.solve(rhs), rtol=0, atol=1e-13 * np.abs(phi).max())
    assert abs(phi.mean()) < 1e-15
    walled = np.array([not p for p in grid.periodic], dtype=np.int64)
    u, v, w, p = (grid.zeros() for _ in range(4))
    for a, f in enumerate((u, v, w)):
        f[1:-1, 1:-1, 1:-1] = rng.standard_normal(grid.shape)
        if walled[a]:  # no flow through the walls: the face at x_a = L_a carries zero
            np.moveaxis(f, a, 0)[grid.shape[a]] = 0.0
    fill_velocity_ghosts(u, v, w, walled)
    lines.project(u, v, w, p, 1e-3)
    fill_velocity_ghosts(u, v, w, walled)
    div = np.empty(grid.shape)
    divergence(u, v, w, grid.dx, 1.0, div)
    assert np.abs(div).max() * grid.dx < 1e-12


def test_the_predictor_skips_only_cells_inside_the_wall_for_all_three_components(scenes_dir):
    """In the pipe the predictor steps the rows' cells between the first and the last that is
    fluid for some component; (7) then sets all the others to U = 0, so the step is bit for bit
    the step over every cell (spheres, contacts and the flow-rate control included)."""
    scene = Scene.from_file(scenes_dir / "first.toml")
    skipping, whole = Simulation(scene), Simulation(scene)
    whole._rows = RowExtent.whole(whole.grid.shape)
    rows = skipping._rows
    ny, nz = skipping.grid.shape[1:]
    stepped = np.zeros((ny + 2, nz + 2), dtype=bool)
    for j in range(ny + 2):
        stepped[j, rows.k_first[j]:rows.k_last[j] + 1] = True
    for pts in skipping.wall.points:
        solid = np.zeros_like(stepped)
        solid[pts.solid_j, pts.solid_k] = True
        assert not (~stepped[1:-1, 1:-1] & ~solid[1:-1, 1:-1]).any()
    solid_u = skipping.wall.points[0].solid_j.size / (ny * nz)
    assert 1.0 - stepped[1:-1, 1:-1].mean() > 0.9 * solid_u  # nearly all outside the circle
    for sim in (skipping, whole):
        sim.run_steps(3)
    for name in ("u", "v", "w", "p"):
        np.testing.assert_array_equal(getattr(skipping, name), getattr(whole, name), name)
    np.testing.assert_array_equal(skipping.particles.position, whole.particles.position)


def test_the_wall_forcing_and_the_flow_rate_by_rows_are_those_of_the_point_lists(scenes_dir):
    """(7) and the flow-rate correction walk the cross-section by rows of fluid (k_first..k_last
    per row) instead of lists of points: the same points, the same values."""
    sim = Simulation(Scene.from_file(scenes_dir / "first.toml"))
    rng = np.random.default_rng(4)
    for pts in sim.wall.points:
        f = rng.standard_normal(sim.grid.padded)
        expected = f.copy()
        targets = pts.weight * expected[1:-1][:, pts.j_nb, pts.k_nb]
        expected[1:-1, pts.j, pts.k] = targets
        expected[1:-1, pts.solid_j, pts.solid_k] = 0.0
        force_wall(f, pts.j, pts.k, pts.j_nb, pts.k_nb, pts.weight, *pts.fluid_rows.bounds,
                   np.zeros((sim.grid.shape[0], pts.j.size)))
        np.testing.assert_array_equal(f, expected)
    fields = [rng.standard_normal(sim.grid.padded) for _ in range(3)]
    fill_velocity_ghosts(*fields, sim.walled)
    stale = [f.copy() for f in fields]
    for f in stale:  # the predictor leaves its ghosts to the wall: (7) must not read them
        for a in range(3):
            np.moveaxis(f, a, 0)[[0, -1]] = np.nan
    sim.wall.force(*fields)
    sim.wall.force(*stale)
    for f, g in zip(fields, stale, strict=True):
        np.testing.assert_array_equal(f, g)
    flow, u = sim.flow, rng.standard_normal(sim.grid.padded)
    listed = u[1:-1][:, flow.fj, flow.fk].sum() * sim.grid.dx**2 / sim.grid.shape[0]
    assert flow.flow_rate(u) == pytest.approx(listed, rel=1e-13)
    shifted = u.copy()
    add_uniform(shifted, *flow.rows.bounds, 0.25)
    expected = u.copy()
    expected[1:-1, flow.fj, flow.fk] += 0.25
    np.testing.assert_array_equal(shifted, expected)
    with pytest.raises(ValueError, match="one run of k"):
        RowExtent.of_points(np.array([1, 1]), np.array([2, 4]))
