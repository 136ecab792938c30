"""The fluid step on the device (engine/cuda) against the CPU path.

Under Numba's CUDA simulator (tests/conftest.py; PIPEBED_TEST_GPU=1 for the real device) every
kernel of the fluid step on a pipe of 8 x 16 x 16 cells matches its CPU twin to 1e-12, a few
whole steps match the CPU steps, and a checkpoint of one device resumes on the other as an
uninterrupted run. ``numerics.device = "cuda"`` is refused, with its reason and key path, where
the process has no usable GPU.
"""

from __future__ import annotations

import os
import subprocess
import sys
import types

import numpy as np
import pytest
import scipy.fft
from pydantic import ValidationError

from pipebed.engine import boundary, fluid, pressure
from pipebed.engine.cuda import SIMULATOR_SWITCH_S, device
from pipebed.engine.cuda import boundary as dboundary
from pipebed.engine.cuda import fluid as dfluid
from pipebed.engine.cuda.flowrate import DeviceFlowRate
from pipebed.engine.cuda.pressure import DevicePoisson
from pipebed.engine.cuda.simulation import DeviceSimulation
from pipebed.engine.cuda.walls import DevicePipeWall
from pipebed.engine.grid import Grid
from pipebed.engine.scene import Scene, format_errors
from pipebed.engine.simulation import Simulation

TOL = 1e-12
PIPE = {"fluid": {"density": 1000.0, "kinematic_viscosity": 1e-5},
        "domain": {"kind": "pipe", "diameter": 5e-3, "length": 3e-3, "box_width": 6e-3},
        "flow": {"bulk_velocity": 0.2}, "gravity": [0.0, 0.0, 0.0],
        "numerics": {"dx": 3.75e-4, "cfl": 0.5}, "run": {"steps": 4}}
"""A pipe of 8 x 16 x 16 cells (D = 13.3 dx) with its flow-rate control."""
CHANNEL = {"fluid": {"density": 1000.0, "kinematic_viscosity": 1e-5},
           "domain": {"kind": "box", "size": [3e-3, 6e-3, 4.5e-3],
                      "walls": ["y-", "y+", "z-", "z+"]},
           "flow": {"bulk_velocity": 0.1}, "gravity": [0.0, 0.0, 0.0],
           "numerics": {"dx": 3.75e-4, "dt": 2e-4}, "run": {"steps": 4}}
"""A duct of 8 x 16 x 12 cells walled in y and z: the DCT-II transforms and the wall ghosts."""
CLOSED = {"fluid": {"density": 1000.0, "kinematic_viscosity": 1e-5},
          "domain": {"kind": "box", "size": [3e-3, 4.5e-3, 4.5e-3],
                     "walls": ["x-", "x+", "y-", "y+", "z-", "z+"]},
          "gravity": [0.0, 0.0, 0.0], "numerics": {"dx": 3.75e-4, "dt": 2e-4},
          "run": {"steps": 4}}
"""A closed box of 8 x 12 x 12 cells without a flow: Neumann lines along x, no flow control."""


def scene(base: dict, device_name: str = "cpu", **numerics: object) -> Scene:
    data = {**base, "numerics": {**base["numerics"], "device": device_name, **numerics}}
    return Scene.model_validate(data)


def close(a: np.ndarray, b: np.ndarray, tol: float = TOL) -> None:
    scale = max(float(np.abs(a).max()), 1e-300)
    assert np.abs(np.asarray(a) - np.asarray(b)).max() <= tol * scale


def random_fields(grid: Grid, walled: np.ndarray, seed: int = 1) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    out = [rng.standard_normal(grid.padded) for _ in range(4)]
    boundary.fill_velocity_ghosts(*out[:3], walled)
    boundary.fill_ghosts(out[3], boundary.PRESSURE, walled)
    return out


def with_spheres(base: dict, collisions: bool) -> dict:
    """``base`` with two spheres of 4 cells (gravity on): one free near the wall, one free
    across the periodic seam x = 0; ``collisions`` on needs the pipe long enough for the contact
    search (the contacts then run on the host)."""
    data = {**base, "gravity": [0.0, 0.0, -9.81],
            "species": [{"name": "s", "diameter": 1.5e-3, "density": 2500.0}],
            "particles": [{"species": "s", "position": [1.5e-3, 3e-3, 1.9e-3],
                           "velocity": [0.01, 0.0, -0.01]},
                          {"species": "s", "position": [0.2e-3, 3.4e-3, 3.8e-3],
                           "angular_velocity": [0.0, 5.0, 0.0]}],
            "collisions": {"enabled": collisions}}
    if collisions:
        data["domain"] = {**base["domain"], "length": 8.25e-3}
    return data


def perturbed_state(sim: Simulation, amplitude: float = 0.02, seed: int = 3) -> dict:
    """The state of ``sim`` with a random perturbation of u, v, w (ghosts filled): a flow with
    every component non-zero for the step to act on."""
    state = {k: np.array(v, copy=True) for k, v in sim.state_arrays().items()}
    rng = np.random.default_rng(seed)
    for name in ("u", "v", "w"):
        state[name][1:-1, 1:-1, 1:-1] += amplitude * rng.standard_normal(sim.grid.shape)
    boundary.fill_velocity_ghosts(state["u"], state["v"], state["w"], sim.walled)
    return state


# ---- the device and the scene key ------------------------------------------------------------
@pytest.mark.parametrize(("simulated", "interval"), [("1", SIMULATOR_SWITCH_S), ("0", 0.005)])
def test_only_the_simulator_shortens_the_thread_switch_interval(simulated, interval):
    """Under the simulator engine/cuda sets the 0.1 ms switch interval that keeps its block
    manager's polling from stalling the simulated threads (a launch ran 10-100x slower at the
    default); on a GPU, or importing it for a CPU run, Python's default 5 ms stays."""
    code = "import sys, pipebed.engine.cuda; print(sys.getswitchinterval())"
    env = {**os.environ, "NUMBA_ENABLE_CUDASIM": simulated}
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True,
                         text=True, env=env).stdout
    assert float(out) == pytest.approx(interval)


def test_device_key_defaults_to_cpu_and_cuda_builds_a_device_simulation():
    assert Scene.model_validate(PIPE).numerics.device == "cpu"
    assert type(Simulation(scene(PIPE))) is Simulation
    assert type(Simulation(scene(PIPE, "cuda"))) is DeviceSimulation


INSTALL = "; pip install 'pipebed[cuda]'"


@pytest.mark.parametrize("missing, reason", [
    ("numba_cuda", "numba-cuda (Numba's CUDA target) is not installed" + INSTALL),
    ("gpu", "no CUDA GPU is visible to Numba (numba.cuda.is_available() is false)"),
    ("cupy", "CuPy (the cuFFT transforms of the projection) is not installed" + INSTALL),
    ("driver", "Numba's CUDA target cannot start (OSError: no libcuda)"),
])
def test_cuda_is_refused_with_its_reason_and_key_path(monkeypatch, missing, reason):
    """Outside the simulator a missing numba-cuda, GPU or CuPy (or a broken driver) refuses the
    scene at validation (``pipebed check``) on the line ``numerics.device: ...``; the same
    scene on the cpu still validates."""
    monkeypatch.setattr(device, "simulator", lambda: False)
    monkeypatch.setattr(device, "installed", lambda name: name != missing)

    def present() -> bool:
        if missing == "driver":
            raise OSError("no libcuda")
        return missing != "gpu"

    monkeypatch.setattr(device, "gpu_present", present)
    with pytest.raises(ValidationError) as exc:
        scene(PIPE, "cuda")
    assert format_errors(exc.value) == [f"numerics.device: device 'cuda' cannot run here: {reason}"]
    scene(PIPE)


@pytest.fixture
def gpu_arrays(monkeypatch: pytest.MonkeyPatch) -> None:
    """The GPU's array handling, under the simulator: fields and kernel arguments as Numba
    device arrays (the simulator's), a stand-in ``cupy`` whose ``asarray`` views one without a
    copy, and scipy.fft as ``cupyx.scipy.fft``; the kernels still simulated."""
    if not device.simulator():
        pytest.skip("the real device runs the real branches")
    from numba.cuda.simulator.cudadrv.devicearray import FakeCUDAArray

    def asarray(a: object) -> np.ndarray:
        return a._ary if isinstance(a, FakeCUDAArray) else np.asarray(a)

    cupy = types.SimpleNamespace(asarray=asarray, asnumpy=np.array,
                                 ascontiguousarray=np.ascontiguousarray)
    cupyx = types.ModuleType("cupyx")
    cupyx.scipy = types.SimpleNamespace(fft=scipy.fft)
    monkeypatch.setitem(sys.modules, "cupy", cupy)
    monkeypatch.setitem(sys.modules, "cupyx", cupyx)
    monkeypatch.setitem(sys.modules, "cupyx.scipy", cupyx.scipy)
    monkeypatch.setitem(sys.modules, "cupyx.scipy.fft", scipy.fft)
    monkeypatch.setattr(device, "simulator", lambda: False)
    monkeypatch.setattr(device, "unavailable_reason", lambda: None)
    monkeypatch.setattr(dboundary, "_SPARE", [])


@pytest.mark.filterwarnings("ignore:invalid value encountered")
def test_the_gpu_array_branches_match_the_cpu_path(gpu_arrays):
    """Two spheres in the pipe for 2 steps with the fields as Numba device arrays and the
    checkpoint copied back from them; a failed step's undo on them (a duct)."""
    from numba.cuda.simulator.cudadrv.devicearray import FakeCUDAArray

    from pipebed.engine.simulation import SimulationError

    data = with_spheres(PIPE, collisions=False)
    cpu, dev = Simulation(scene(data)), Simulation(scene(data, "cuda"))
    assert isinstance(dev.fields.u, FakeCUDAArray)
    for _ in range(2):
        cpu.step()
        dev.step()
    state = dev.state_arrays()
    for name in ("u", "v", "w", "p"):
        assert isinstance(state[name], np.ndarray)
        close(getattr(cpu, name), state[name])
    close(cpu.particles.position, dev.particles.position)
    duct = Simulation(scene(CHANNEL, "cuda"))
    state = perturbed_state(duct)
    state["w"][3, 4, 5] = np.nan
    duct.load_state(state)
    with pytest.raises(SimulationError, match="not finite"):
        duct.step()
    assert duct.step_count == 0
    for name in ("u", "v", "w", "p"):
        np.testing.assert_array_equal(getattr(duct, name), state[name])


# ---- each kernel against its CPU twin --------------------------------------------------------
@pytest.mark.parametrize("walls", [(), ("y-", "y+", "z-", "z+"), ("x-", "x+", "y-", "y+")])
def test_ghosts_match(walls):
    grid = Grid((8, 16, 16), 0.1, walls)
    walled = np.array([not p for p in grid.periodic], dtype=np.int64)
    rng = np.random.default_rng(0)
    host = [rng.standard_normal(grid.padded) for _ in range(4)]
    dev = [device.to_device(f) for f in host]
    boundary.fill_velocity_ghosts(*host[:3], walled)
    boundary.fill_ghosts(host[3], boundary.PRESSURE, walled)
    dboundary.fill_velocity_ghosts(*dev[:3], walled)
    dboundary.fill_ghosts(dev[3:], (boundary.PRESSURE,), walled)
    for h, d in zip(host, dev, strict=True):
        np.testing.assert_array_equal(device.to_host(d), h)


def test_predictor_matches():
    grid = Grid((8, 16, 16), 1e-3)
    walled = np.zeros(3, dtype=np.int64)
    u, v, w, p = random_fields(grid, walled)
    rhs = [np.random.default_rng(9 + c).standard_normal(grid.padded) for c in range(3)]
    args = (1e-3, grid.dx, 1e-4, 25.0 / 60.0, -17.0 / 60.0, 8.0 / 60.0, 0.7)
    d_in = [device.to_device(a) for a in (u, v, w, p)]
    d_star = [device.zeros(grid.padded) for _ in range(3)]
    d_rhs = [device.to_device(a) for a in rhs]
    star = [grid.zeros() for _ in range(3)]
    rows = fluid.RowExtent.whole(grid.shape)
    fluid.predictor(u, v, w, p, *star, *rhs, *args, *rows.bounds)
    dfluid.predictor(*d_in, *d_star, *d_rhs, *args)
    for h, d in zip(star + rhs, d_star + d_rhs, strict=True):
        close(h[1:-1, 1:-1, 1:-1], device.to_host(d)[1:-1, 1:-1, 1:-1])


def test_max_speed_matches_and_sees_a_nan():
    grid = Grid((8, 16, 16), 1e-3)
    u, v, w, _ = random_fields(grid, np.zeros(3, dtype=np.int64))
    speed = dfluid.MaxSpeed(grid.shape)
    assert speed(*(device.to_device(a) for a in (u, v, w))) == fluid.max_speed(u, v, w)
    v[3, 4, 5] = np.nan
    assert np.isnan(speed(*(device.to_device(a) for a in (u, v, w))))


def test_pipe_wall_and_flow_rate_match():
    sim = Simulation(scene(PIPE))
    state = perturbed_state(sim)
    host = [state[n].copy() for n in "uvw"]
    dev = [device.to_device(state[n]) for n in "uvw"]
    sim.wall.force(*host)
    DevicePipeWall(sim.wall).force(*dev)
    for h, d in zip(host, dev, strict=True):
        np.testing.assert_array_equal(device.to_host(d), h)
    dflow = DeviceFlowRate(sim.flow)
    assert abs(dflow.flow_rate(dev[0]) / sim.flow.flow_rate(host[0]) - 1.0) < TOL
    sim.flow.correct(host[0], 1e-4)
    dflow.correct(dev[0], 1e-4)
    close(host[0], device.to_host(dev[0]))
    assert abs(dflow.gx / sim.flow.gx - 1.0) < 1e-10


@pytest.mark.parametrize("shape, walls", [((8, 16, 16), ()), ((8, 16, 12), ("y-", "y+")),
                                          ((8, 12, 12), ("x-", "x+", "z-", "z+")),
                                          ((2, 16, 16), ())])
def test_projection_matches(shape, walls):
    """Divergence, transforms, lines along x (cyclic or not; the all-axes solve at nx = 2),
    correction and ghosts: the projected fields and p match to 1e-12."""
    grid = Grid(shape, 1e-3, walls)
    walled = np.array([not p for p in grid.periodic], dtype=np.int64)
    u, v, w, p = random_fields(grid, walled)
    dev = [device.to_device(a) for a in (u, v, w, p)]
    host = pressure.PoissonSolver(grid)
    host.project(u, v, w, p, 1e-4)
    solver = DevicePoisson(grid)
    assert solver.lines == (shape[0] > 2)
    solver.project(*dev, 1e-4)
    for h, d in zip((u, v, w, p), dev, strict=True):
        close(h, device.to_host(d))


# ---- whole steps -------------------------------------------------------------------------------
@pytest.mark.parametrize("base", [PIPE, CHANNEL, CLOSED], ids=["pipe", "duct", "closed"])
def test_steps_match_the_cpu_path(base):
    cpu, dev = Simulation(scene(base)), Simulation(scene(base, "cuda"))
    state = perturbed_state(cpu)
    cpu.load_state(state)
    dev.load_state(state)
    for _ in range(3):
        cpu.step()
        dev.step()
        assert dev.dt == pytest.approx(cpu.dt, rel=TOL)
    for name in ("u", "v", "w", "p"):
        close(getattr(cpu, name), getattr(dev, name))
    assert dev.pressure_gradient() == pytest.approx(cpu.pressure_gradient(), rel=1e-10, abs=0)
    assert dev.flow_rate() == pytest.approx(cpu.flow_rate(), rel=TOL)
    assert dev.kinetic_energy() == pytest.approx(cpu.kinetic_energy(), rel=TOL)
    assert set(dev.timers) == {"advection_diffusion", "pressure"} | (
        {"wall_forcing"} if base is PIPE else set()) | ({"correction"} if "flow" in base else set())


def test_checkpoints_resume_on_either_device():
    """CPU 2 steps -> cuda 2 steps, and cuda 2 steps -> CPU 2 steps, each equal to 4 CPU steps
    uninterrupted; the checkpoint holds host arrays under the same keys on both devices."""
    whole = Simulation(scene(PIPE))
    start = perturbed_state(whole)
    whole.load_state(start)
    whole.run_steps(4)
    for first, second in (("cpu", "cuda"), ("cuda", "cpu")):
        a = Simulation(scene(PIPE, first))
        a.load_state(start)
        a.run_steps(2)
        state = a.state_arrays()
        assert all(isinstance(v, np.ndarray) for v in state.values())
        b = Simulation(scene(PIPE, second))
        b.load_state({k: np.array(v, copy=True) for k, v in state.items()})
        b.run_steps(2)
        assert (b.step_count, b.t) == (whole.step_count, pytest.approx(whole.t, rel=TOL))
        for name in ("u", "v", "w", "p"):
            close(getattr(whole, name), getattr(b, name))
        assert b.flow.gx_step == pytest.approx(whole.flow.gx_step, rel=1e-10)


def test_steps_with_two_spheres_match_the_cpu_path():
    """The whole stage with the device IBM (engine/cuda/ibm.py) in its column: two spheres in
    the pipe, free motion on the device; 2 steps match the CPU path to 1e-12 (fields, particle
    state and the hydrodynamic force)."""
    data = with_spheres(PIPE, collisions=False)
    cpu, dev = Simulation(scene(data)), Simulation(scene(data, "cuda"))
    assert [m.name for m in dev.forcings] == ["wall_forcing", "particles"]
    for _ in range(2):
        cpu.step()
        dev.step()
    for name in ("u", "v", "w", "p"):
        close(getattr(cpu, name), getattr(dev, name))
    for name in ("position", "velocity", "angular_velocity"):
        close(getattr(cpu.particles, name), getattr(dev.particles, name))
    close(cpu.particle_model.hydrodynamic_force, dev.particle_model.hydrodynamic_force, 1e-10)
    assert "particles" in dev.timers


def test_a_checkpoint_with_spheres_and_contacts_resumes_on_the_other_device():
    """Two spheres with collisions (the contact sub-steps on the host): 1 CPU step then 1 cuda
    step equals 2 CPU steps, the particle state and contact history travelling in the
    checkpoint."""
    data = with_spheres(PIPE, collisions=True)
    whole = Simulation(scene(data))
    whole.run_steps(2)
    a = Simulation(scene(data))
    a.step()
    b = Simulation(scene(data, "cuda"))
    b.load_state({k: np.array(v, copy=True) for k, v in a.state_arrays().items()})
    b.step()
    for name in ("u", "v", "w", "p"):
        close(getattr(whole, name), getattr(b, name))
    for name in ("position", "velocity", "angular_velocity"):
        close(getattr(whole.particles, name), getattr(b.particles, name))


@pytest.mark.filterwarnings("ignore:invalid value encountered")
def test_a_failed_step_restores_the_device_state():
    """The guard's undo on the device: a non-finite field puts back the state of the step's
    start and names the field."""
    from pipebed.engine.simulation import SimulationError

    sim = Simulation(scene(CHANNEL, "cuda"))
    state = perturbed_state(sim)
    state["v"][4, 5, 6] = np.inf
    sim.load_state(state)
    before = sim.v.copy()
    with pytest.raises(SimulationError, match="field .*v.* is not finite"):
        sim.step()
    assert sim.step_count == 0
    np.testing.assert_array_equal(sim.v, before)


def test_a_store_run_on_one_device_resumes_on_the_other():
    """``pipebed run --resume`` takes the stored scene with numerics.device changed (and
    nothing else but the end of the run)."""
    from pipebed.engine.run import continues

    assert continues(scene(PIPE), scene(PIPE, "cuda"))
    assert continues(scene(PIPE, "cuda"), scene(PIPE))
    assert not continues(scene(PIPE), scene(PIPE, "cuda", cfl=0.4))
