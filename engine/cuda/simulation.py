"""``DeviceSimulation``: engine/simulation.py's step with its fields and models on the device.

The set-up (grid, wall lists, flow-rate target, placement, the developed initial profile) is the
host ``Simulation``'s, run once; then the fields are copied to the device and the models are
replaced by their device twins (same names, same checkpoint keys). The stage is the same column
of calls as on the host (method.md section 3):

    u*   predictor (5)-(6)                     engine.cuda.fluid.predictor
    u**  pipe-wall forcing (7), (12)           engine.cuda.walls.DevicePipeWall.stage
    u*** particle forcing (8), particle motion engine.cuda.ibm.CudaParticleModel.stage
    u^k  projection (9)-(11)                   engine.cuda.pressure.DevicePoisson.project
         flow-rate control                     engine.cuda.flowrate.DeviceFlowRate.stage

Fields stay on the device. ``u``, ``v``, ``w``, ``p`` read on the host (the writers' frames and
snapshots, ``state_arrays`` for the checkpoint, the diagnostics) are copies made at that moment;
``load_state`` copies a checkpoint to the device, so a checkpoint of either device resumes on the
other. The timers synchronise with the device before reading the clock.
"""

from __future__ import annotations

from time import perf_counter
from typing import Any

import numpy as np

from .. import rk3
from ..scene import Scene
from ..simulation import Simulation
from . import device
from .boundary import fill_velocity_ghosts
from .device import Fields
from .flowrate import DeviceFlowRate
from .fluid import MaxSpeed, predictor
from .pressure import DevicePoisson
from .walls import DevicePipeWall

FIELDS = ("u", "v", "w", "p")


def _host_field(name: str) -> property:
    """A field as the host sees it: its host array during the set-up, then a fresh copy of the
    device array into it at every read."""

    def get(self: DeviceSimulation) -> np.ndarray:
        host = self._host[name]
        if self.fields is not None:
            device.to_host(getattr(self.fields, name), out=host)
        return host

    def set_(self: DeviceSimulation, value: np.ndarray) -> None:
        self._host[name] = value

    return property(get, set_, doc=f"{name} on the host (a copy of the device's)")


class DeviceSimulation(Simulation):
    """A scene stepped on the device (``numerics.device = "cuda"``)."""

    u = _host_field("u")
    v = _host_field("v")
    w = _host_field("w")
    p = _host_field("p")

    def __init__(self, scene: Scene) -> None:
        reason = device.unavailable_reason()
        if reason is not None:
            raise RuntimeError(f"numerics.device = 'cuda': {reason}")
        self._host: dict[str, np.ndarray] = {}
        self.fields: Fields | None = None
        super().__init__(scene)
        fields = Fields(self.grid.padded)
        for name in FIELDS:
            device.upload(getattr(fields, name), self._host[name])
        self.fields = fields
        self.pressure = DevicePoisson(self.grid)
        self._speed_of = MaxSpeed(self.grid.shape)
        self.wall = DevicePipeWall(self.wall) if self.wall is not None else None
        self.flow = DeviceFlowRate(self.flow) if self.flow is not None else None
        self.forcings = [m for m in (self.wall, self.particle_model) if m]
        self.corrections = [self.flow] if self.flow is not None else []

    def _particle_model_class(self) -> type:
        from .ibm import CudaParticleModel

        return CudaParticleModel

    def stage(self, k: int, dt: float) -> None:
        """RK3 stage k (0, 1, 2) of a step of length dt: ``Simulation.stage`` on the device."""
        f = self.fields
        zeta_dt = rk3.ZETA[k] * dt
        gx = self.flow.gx if self.flow is not None else 0.0
        lap = self._lap
        clock = perf_counter()
        for model in self.forcings:
            model.begin_stage(f.u, f.v, f.w)
        us, vs, ws = f.star
        predictor(f.u, f.v, f.w, f.p, us, vs, ws, *f.rhs, self.scene.fluid.kinematic_viscosity,
                  self.grid.dx, dt, rk3.ALPHA[k], rk3.BETA[k], rk3.ZETA[k], gx)
        f.star = [f.u, f.v, f.w]
        f.u, f.v, f.w = us, vs, ws
        fill_velocity_ghosts(f.u, f.v, f.w, self.walled)
        clock = lap("advection_diffusion", clock)
        for model in self.forcings:
            model.stage(f.u, f.v, f.w, k, zeta_dt)
            clock = lap(model.name, clock)
        self.pressure.project(f.u, f.v, f.w, f.p, zeta_dt)
        clock = lap("pressure", clock)
        for model in self.corrections:
            model.stage(f.u, f.v, f.w, k, zeta_dt)
            clock = lap(model.name, clock)

    def _lap(self, part: str, since: float) -> float:
        device.synchronize()
        return super()._lap(part, since)

    def _max_speed(self) -> float:
        if self.fields is None:
            return super()._max_speed()
        f = self.fields
        return self._speed_of(f.u, f.v, f.w)

    def _kinematics(self) -> dict[str, Any]:
        out: dict[str, Any] = dict(self.fields.arrays())
        for model in self.forcings + self.corrections:
            out.update({f"{model.name}.{k}": v for k, v in model.kinematics().items()})
        return out

    def _keep_previous(self) -> None:
        """The state at the start of the step, copied on the device (the fields) or the host
        (the models' kinematics, host arrays), so that a failing step can be undone."""
        now = self._kinematics()
        if self._previous is None:
            self._previous = {k: device.empty_like(v) for k, v in now.items()}
        for k, v in now.items():
            device.copy(self._previous[k], v)
        self._previous_clock = (self.t, self.step_count)

    def _restore_previous(self) -> None:
        self._speed = None
        for k, v in self._kinematics().items():
            device.copy(v, self._previous[k])
        self.t, self.step_count = self._previous_clock

    def flow_rate(self) -> float:
        return self.flow.flow_rate(self.fields.u) if self.flow is not None else 0.0

    def load_state(self, state: dict[str, np.ndarray]) -> None:
        """A checkpoint (of either device) onto the device."""
        super().load_state(state)
        for name in FIELDS:
            device.upload(getattr(self.fields, name), np.asarray(state[name]))

