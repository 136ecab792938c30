"""Numerical stability at the extremes (issue 8): every case of ``engine.extremes`` either runs
soundly (finite, bounded, no growing overlap, flow rate held, particles inside the pipe) or is
refused up front with a message that says why. Small grids (6 cells per diameter, 40 steps)
here; the same cases at 8 cells per diameter and 200 steps run in benchmarks/tradeoff.py.
The settling sphere at density ratios 0.5 ... 100 is checked more closely in
tests/test_particles_flow.py."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from pipebed.engine.extremes import CASES, run_soundly
from pipebed.engine.fluid import max_speed
from pipebed.engine.scene import format_errors

CELLS, STEPS = 6, 40
REFUSED = {
    "case 3 at 4 cells per d": ("species.1.diameter", "cells_per_diameter >= 8"),
    "case 3 at 6 cells per d": ("species.1.diameter", "cells_per_diameter >= 8"),
    "rho_p/rho_f 1.06 in pipe flow": ("species.0.density", "unstable", "cells per diameter"),
    "dt 1e-3 s beyond the limit": ("numerics.dt", "stability limit", "give numerics.cfl"),
}


@pytest.mark.parametrize("case", [c for c in CASES if c in REFUSED])
def test_refused_with_a_message_that_says_what_to_change(scenes_dir, case):
    with pytest.raises(ValidationError) as info:
        CASES[case](scenes_dir, CELLS, STEPS)
    msg = " ".join(format_errors(info.value))
    for part in REFUSED[case]:
        assert part in msg


@pytest.mark.parametrize("case", [c for c in CASES if c not in REFUSED])
def test_runs_soundly(scenes_dir, case):
    scene = CASES[case](scenes_dir, CELLS, STEPS)
    sim, sound = run_soundly(scene, STEPS)
    assert not sound.problems(), sound
    if case.startswith("Shields"):
        theta = float(case.split()[1])
        assert scene.derived().shields["large"] == pytest.approx(theta, rel=0.02)
    if case == "Re_b 2000":
        assert scene.derived().reynolds_bulk == pytest.approx(2000.0, rel=1e-3)
    if case.startswith("settled bed"):
        assert "settled_start" in sim.models
    if case == "CFL 1.6, adapted":  # the last step's CFL number, from the speed after it
        assert max_speed(sim.u, sim.v, sim.w) * sim.dt / sim.grid.dx < 1.6 * 1.05
    if case == "rho_p/rho_f 1, settling in a box":
        assert sound.max_speed_ratio == 0.0


def test_cases_cover_the_extremes_of_issue_8():
    """Density ratios 0.5 ... 100, 4 and 6 cells, a packed bed, touching starts, the time step
    at and beyond its limit, Re_b 2000, Shields 0.005 ... 0.5."""
    names = " | ".join(CASES)
    for part in ("0.5,", "1,", "1.05,", "2.5,", "10,", "100,", "4 cells", "6 cells", "settled",
                 "touching", "beyond the limit", "CFL 1.6", "Re_b 2000", "Shields 0.5",
                 "Shields 0.005"):
        assert part in names, part
