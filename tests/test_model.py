"""The model interface (engine/model.py): Simulation steps whatever models it holds, times them
and keeps their state in its checkpoint, so a new model touches its module and the assembly."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from pipebed.engine import Scene
from pipebed.engine.model import StageModel
from pipebed.engine.simulation import Simulation

PIPE = {"name": "m", "fluid": {"density": 1000.0, "kinematic_viscosity": 1e-6},
        "domain": {"kind": "pipe", "diameter": 5e-3, "length": 4e-3, "box_width": 6e-3},
        "flow": {"bulk_velocity": 0.01},
        "species": [{"name": "a", "diameter": 1e-3, "density": 2500.0, "count": 3}],
        "numerics": {"cells_per_diameter": 4, "particle_substeps": 2}, "run": {"steps": 3}}


class Counter(StageModel):
    """A toy model: counts its stages (its state) and adds nothing to the fields."""

    name = "counter"

    def __init__(self) -> None:
        self.stages: list[int] = []
        self.n = np.zeros(1)

    def stage(self, u: np.ndarray, v: np.ndarray, w: np.ndarray, k: int, zeta_dt: float) -> None:
        self.stages.append(k)
        self.n += 1

    def state_arrays(self) -> dict[str, np.ndarray]:
        return {"n": self.n.copy()}

    def load_state(self, state: Mapping[str, np.ndarray]) -> None:
        self.n[:] = state["n"]


def test_a_new_model_is_stepped_timed_and_checkpointed() -> None:
    sim = Simulation(Scene.model_validate(PIPE))
    assert [m.name for m in sim.forcings] == ["wall_forcing", "particles"]
    assert [m.name for m in sim.corrections] == ["correction"]
    counter = Counter()
    sim.forcings.append(counter)
    sim.run_steps(2)
    assert counter.stages == [0, 1, 2, 0, 1, 2]
    assert {"wall_forcing", "particles", "counter", "correction"} <= set(sim.timers)
    state = sim.state_arrays()
    assert state["counter.n"][0] == 6
    other = Simulation(Scene.model_validate(PIPE))
    other.forcings.append(Counter())
    other.load_state(state)
    assert other.forcings[-1].n[0] == 6


def test_a_checkpoint_of_the_models_continues_bit_for_bit() -> None:
    """Wall, particles with contacts and flow-rate control: a simulation loaded from another's
    state_arrays takes the next step exactly as the original does."""
    first = Simulation(Scene.model_validate(PIPE))
    first.run_steps(2)
    state = {k: np.array(v, copy=True) for k, v in first.state_arrays().items()}
    assert {"particles.position", "particles.ibm_momentum_prev", "correction.gx"} <= set(state)
    assert any(k.startswith("particles.contact_") for k in state)
    second = Simulation(Scene.model_validate(PIPE))
    second.load_state(state)
    first.step()
    second.step()
    a, b = first.state_arrays(), second.state_arrays()
    assert a.keys() == b.keys()
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    assert first.pressure_gradient() == second.pressure_gradient()
