"""What a model of the time step is: its stage work, its checkpoint state, its timer.

``Simulation`` assembles the models a scene needs (the pipe wall, the particles, the flow-rate
control) into two columns of the RK3 stage of method.md section 3,

    forcings     after the predictor, in order: u* -> u** (wall, (7), (12)) -> u*** (IBM, (8))
    corrections  after the projection (9)-(11): the constant flow rate

and steps them; a new model is a class with these methods in its own module and one line of the
assembly. The checkpoint keeps each model's ``state_arrays`` under its ``name``; a failed step
restores its ``kinematics``.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np


class StageModel:
    """One model of the step; every method but ``stage`` does nothing unless overridden."""

    name: str = "model"
    """Its timer and its namespace in the checkpoint."""

    def begin_stage(self, u: np.ndarray, v: np.ndarray, w: np.ndarray) -> None:
        """Before the predictor of each stage (the velocity field u^{k-1})."""

    def stage(self, u: np.ndarray, v: np.ndarray, w: np.ndarray, k: int, zeta_dt: float) -> None:
        """Its work in RK3 stage k (0, 1, 2) of length zeta_k dt, in place on u, v, w."""
        raise NotImplementedError

    def kinematics(self) -> dict[str, np.ndarray]:
        """The arrays a step moves, which a failed step puts back (copied by the caller)."""
        return {}

    def state_arrays(self) -> dict[str, np.ndarray]:
        """Everything a checkpoint needs to continue this model bit for bit."""
        return {}

    def load_state(self, state: Mapping[str, np.ndarray]) -> None:
        """Restore what ``state_arrays`` gave."""
