"""One description of the domain (engine/domain.py) that grid, particles, pipe wall, statistics
and store read."""

from __future__ import annotations

import math

import pytest

from pipebed.engine import Scene
from pipebed.engine.domain import Domain
from pipebed.engine.simulation import Simulation

PIPE = {"name": "d", "fluid": {"density": 1000.0, "kinematic_viscosity": 1e-6},
        "domain": {"kind": "pipe", "diameter": 5e-3, "length": 4e-3, "box_width": 6e-3},
        "flow": {"bulk_velocity": 0.01}, "species": [{"name": "a", "diameter": 1e-3,
                                                      "density": 2500.0, "count": 2}],
        "numerics": {"cells_per_diameter": 4}, "run": {"steps": 1}}


def test_the_pipe_domain_is_read_by_grid_wall_particles_and_statistics() -> None:
    from pipebed.engine.stats import ParticleStatistics

    sim = Simulation(Scene.model_validate(PIPE))
    dom = sim.domain
    assert dom.lengths == sim.grid.lengths
    assert sim.grid.periodic == dom.periodic == (True, True, True)
    assert sim.wall.centre == dom.centre == (dom.lengths[1] / 2, dom.lengths[2] / 2)
    assert sim.wall.radius == dom.radius == 2.5e-3
    geometry = sim.contacts.geometry
    assert (geometry.pipe_centre_y, geometry.pipe_centre_z) == dom.centre
    assert geometry.pipe_radius == dom.radius
    assert ParticleStatistics.for_simulation(sim).floor == dom.floor(2) == dom.centre[1] - 2.5e-3
    assert dom.fluid_volume == pytest.approx(math.pi / 4 * 5e-3**2 * dom.lengths[0])


def test_attributes_round_trip_and_bad_domains_say_which_key() -> None:
    dom = Domain("box", (1.0, 2.0, 3.0), ("z-", "z+"))
    assert Domain.from_attrs(dom.to_attrs()) == dom
    assert dom.to_attrs()["periodic"] == [True, True, False]
    assert dom.floor(2) == 0.0
    with pytest.raises(ValueError, match="domain.walls"):
        Domain("box", (1.0, 1.0, 1.0), ("q+",))
    with pytest.raises(ValueError, match="domain.diameter"):
        Domain("pipe", (1.0, 1.0, 1.0), ())
    with pytest.raises(ValueError, match="does not fit"):
        Domain("pipe", (1.0, 1.0, 1.0), (), 2.0)
