"""Single precision as a fidelity knob (``numerics.precision``): the key, the fields' type, the
pipe flow against float64 and its convergence order, mass conservation with spheres, and a
float32 run resumed from its checkpoint bit for bit."""

from __future__ import annotations

import numpy as np
import pytest
import zarr
from pydantic import ValidationError

from pipebed.engine import Cancelled, run
from pipebed.engine.grid import Grid
from pipebed.engine.pressure import PoissonSolver, divergence
from pipebed.engine.reference import fitted_order, poiseuille_pipe
from pipebed.engine.scene import DEFAULT_PRECISION, PRESETS, Scene, format_errors

PIPE = {
    "fluid": {"density": 1000.0, "kinematic_viscosity": 1e-6},
    "domain": {"kind": "pipe", "diameter": 5e-3, "length": 1e-2},
    "flow": {"bulk_velocity": 0.1839},
    "species": [{"name": "large", "diameter": 1e-3, "density": 2500.0, "count": 6}],
    "numerics": {"cells_per_diameter": 8},
    "run": {"steps": 10, "seed": 3},
}


def with_numerics(data: dict, **numerics) -> dict:
    return {**data, "numerics": {**data["numerics"], **numerics}}


def errors_of(data: dict) -> list[str]:
    with pytest.raises(ValidationError) as info:
        Scene.model_validate(data)
    return format_errors(info.value)


def test_precision_key_defaults_to_float64_in_every_preset():
    assert DEFAULT_PRECISION == "float64"
    assert Scene.model_validate(PIPE).derived().precision == "float64"
    for name in PRESETS:
        scene = Scene.model_validate(with_numerics(PIPE, fidelity=name))
        assert scene.derived().precision == "float64", name
    single = Scene.model_validate(with_numerics(PIPE, precision="float32")).derived()
    double = Scene.model_validate(with_numerics(PIPE, precision="float64")).derived()
    assert single.precision == "float32"
    assert single.as_dict()["precision"] == "float32"
    # the fluid's share of the memory estimate halves; markers and particles stay
    fluid = double.memory_bytes - single.memory_bytes
    assert fluid == double.n_cells * 24 * 4


@pytest.mark.parametrize("value", ["float16", "double", "single", 32, True])
def test_precision_refuses_other_values_with_the_key_path(value):
    lines = errors_of(with_numerics(PIPE, precision=value))
    assert len(lines) == 1
    assert lines[0].startswith("numerics.precision: ")
    assert "'float64' or 'float32'" in lines[0]


def test_misspelt_precision_key_is_named():
    lines = errors_of(with_numerics(PIPE, precison="float32"))
    assert lines == ["numerics.precison: unknown key 'precison'; did you mean 'precision'?"]


def test_float32_fields_float64_particles_and_no_upcast_after_steps():
    """The fluid fields, the stage stores and the pressure solve's buffers are float32 and
    stay so through the steps; the particles (and the contacts) stay float64."""
    from pipebed.engine.simulation import Simulation

    sim = Simulation(Scene.model_validate(with_numerics(PIPE, precision="float32")))
    sim.run_steps(2)
    arrays = {"u": sim.u, "v": sim.v, "w": sim.w, "p": sim.p, "rhs": sim.pressure.rhs,
              "inv": sim.pressure.inv, **{f"star{i}": a for i, a in enumerate(sim._star)},
              **{f"rhs{i}": a for i, a in enumerate(sim._rhs)}}
    for name, a in arrays.items():
        assert a.dtype == np.float32, name
    if sim.pressure.plans is not None:
        assert sim.pressure.plans.hat.dtype == np.complex64
    for name in ("position", "velocity", "angular_velocity"):
        assert getattr(sim.particles, name).dtype == np.float64, name
    assert sim.particle_model.hydrodynamic_force.dtype == np.float64


@pytest.mark.parametrize("walls", [(), ("z-", "z+"), ("x-", "x+", "y-", "y+", "z-", "z+")])
@pytest.mark.parametrize("lines", [True, False])
@pytest.mark.parametrize("backend", ["fftw", "scipy"])
def test_float32_poisson_solve_is_the_float64_solve_to_round_off(walls, lines, backend):
    """Each transform layout (complex or real y-z spectra, cyclic or Neumann lines, or
    transforms along every axis), planned FFTW or scipy.fft: the float32 phi is float64's to
    2e-6 of its size (float32 round-off; measured at most 3.2e-7) and stays float32."""
    if backend == "fftw":
        pytest.importorskip("pyfftw")
    shape = (24, 18, 14)
    rhs = np.random.default_rng(5).standard_normal(shape)
    rhs -= rhs.mean()
    ref = PoissonSolver(Grid(shape, 0.1, walls), lines, backend=backend).solve(rhs)
    single = PoissonSolver(Grid(shape, 0.1, walls, "float32"), lines, backend=backend)
    phi = single.solve(rhs.astype(np.float32))
    assert phi.dtype == np.float32
    assert np.abs(phi - ref).max() < 2e-6 * np.abs(ref).max()


def pipe_runs(base: Scene, precision: str, cells: tuple[int, ...]):
    scene = Scene.model_validate(with_numerics(base.model_dump(exclude_none=True),
                                               precision=precision))
    return [poiseuille_pipe(scene, c) for c in cells]


def test_float32_pipe_flow_matches_float64_and_keeps_the_order(scenes_dir):
    """Laminar pipe flow at D/dx = 10, 15, 20 from a plug to the steady state: the L2 error
    of the profile (relative to U_b) and -dp/dx (relative) in float32 are float64's to 1e-5 and
    5e-5 (measured: at most 1.3e-6 and 9.4e-6; errors 4.0e-2 to 9.7e-3), the fitted order
    (2.011) to 0.01 (measured 2e-4), the flow rate to 1e-6 (measured 1.6e-8). float32 reaches
    its steady state earlier: increments below half an ulp of u are lost, and the run stops
    changing at all (reference.settle_plug then stops)."""
    base = Scene.from_file(scenes_dir / "poiseuille.toml")
    cells = (10, 15, 20)
    single, double = pipe_runs(base, "float32", cells), pipe_runs(base, "float64", cells)
    for s, d in zip(single, double, strict=True):
        assert abs(s.l2_error - d.l2_error) < 1e-5, (s, d)
        assert abs(s.pressure_gradient_ratio - d.pressure_gradient_ratio) < 5e-5, (s, d)
        assert abs(s.flow_rate_error) < 1e-6, s
    orders = [fitted_order([1.0 / r.cells_per_diameter for r in runs],
                           [r.l2_error for r in runs]) for runs in (single, double)]
    assert orders[0] >= 1.5, orders
    assert abs(orders[0] - orders[1]) < 0.01, orders


def test_float32_divergence_at_round_off_in_the_pipe_with_spheres():
    """After each step of the pipe with six spheres (wall forcing, IBM, projection, flow-rate
    control), |div u| dx / U_b is at float32 round-off: < 3e-6 (measured 3.1e-7; float64
    < 1e-12, measured 5.3e-16)."""
    from pipebed.engine.simulation import Simulation

    worst = {}
    for precision, bound in (("float32", 3e-6), ("float64", 1e-12)):
        sim = Simulation(Scene.model_validate(with_numerics(PIPE, precision=precision)))
        g = sim.grid
        div = np.zeros(g.shape)
        worst[precision] = 0.0
        for _ in range(6):
            sim.step()
            divergence(sim.u.astype(np.float64), sim.v.astype(np.float64),
                       sim.w.astype(np.float64), g.dx, 1.0, div)
            worst[precision] = max(worst[precision], float(np.abs(div).max()) * g.dx / 0.1839)
        assert worst[precision] < bound, worst
    assert worst["float32"] > 1e3 * worst["float64"]  # the check sees float32 round-off


def read_all(store) -> dict[str, np.ndarray]:
    g = zarr.open_group(str(store), mode="r")
    out = {}

    def walk(group, prefix):
        for name, arr in group.arrays():
            out[prefix + name] = arr[...]
        for name, sub in group.groups():
            walk(sub, prefix + name + "/")
    walk(g, "")
    return out


def test_float32_run_resumes_bit_for_bit_and_stores_float64(scenes_dir, tmp_path):
    """Case 3 (coarse, short) in float32, stopped halfway and resumed, is the unbroken run bit
    for bit; the store keeps its float64 arrays (float32 values, converted)."""
    scene = Scene.from_file(scenes_dir / "case3.toml", [
        "numerics.cells_per_diameter=8", "domain.length=1e-2", "run.steps=16",
        "run.output_interval=1e-3", "run.field_interval=2e-3", "run.average_from_t_star=0.0",
        'numerics.precision="float32"'])
    run(scene, tmp_path / "whole.zarr")
    calls = {"n": 0}

    def stop_halfway() -> bool:
        calls["n"] += 1
        return calls["n"] > 9

    with pytest.raises(Cancelled):
        run(scene, tmp_path / "split.zarr", should_stop=stop_halfway)
    run(scene, tmp_path / "split.zarr", resume=True)
    whole, split = read_all(tmp_path / "whole.zarr"), read_all(tmp_path / "split.zarr")
    assert whole.keys() == split.keys()
    for key in whole:
        np.testing.assert_array_equal(whole[key], split[key], err_msg=key)
    u = whole["fields/u"]
    assert u.dtype == np.float64 and u.shape[0] >= 2
    np.testing.assert_array_equal(u.astype(np.float32).astype(np.float64), u)
    assert whole["particles/position"].dtype == np.float64
