"""What a frame reports against the length of the step that reached it: writes
docs/validation_steps.md.

    .venv/bin/python benchmarks/step_length.py

The Zick & Homsy array of shared/scenes/stokes_array.toml (one fixed sphere, periodic box) run to
its steady state at a constant dt, then one step of r dt: the hydrodynamic force and the pressure
gradient of that step against the steady ones, with the particle forcing's slip relaxed at the
rate 1 / tau (tau = dt_max / 3, the engine's) and with Uhlmann's target (tau = None). Then the
start-up: the first step from the developed start (a uniform plug through the sphere at rest) at
dt, dt / 2 and dt / 4. CI runs a small version (tests/test_invariants.py).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from pipebed.engine.scene import Scene, apply_overrides
from pipebed.engine.simulation import Simulation

ROOT = Path(__file__).resolve().parents[1]
SCENE = ROOT.parent / "shared" / "scenes" / "stokes_array.toml"
RATIOS = (1.0, 0.37, 0.1, 0.01)


def scene(cells: int, dt: float | None = None) -> Scene:
    """The scene at ``cells`` per diameter, with the CFL-adapted dt or a fixed ``dt``."""
    data = Scene.from_file(SCENE).model_dump(exclude_none=True)
    data = apply_overrides(data, [f"numerics.cells_per_diameter={cells}", "run.t_end=1.0"])
    if dt is not None:
        data["numerics"].pop("cfl")
        data["numerics"]["dt"] = dt
    return Scene.model_validate(data)


def reported(sim: Simulation) -> np.ndarray:
    return np.array([sim.particle_model.hydrodynamic_force[0, 0], sim.pressure_gradient()])


def steady(sim: Simulation, tolerance: float = 1e-9) -> np.ndarray:
    sim.step()
    before = reported(sim)
    while True:
        sim.run_steps(50)
        now = reported(sim)
        if np.abs(now / before - 1.0).max() < tolerance:
            return now
        before = now


def simulation(sc: Scene, uhlmann: bool) -> Simulation:
    sim = Simulation(sc)
    if uhlmann:
        sim.particle_model.slip_time = None
    return sim


def short_steps(cells: int, uhlmann: bool) -> list[str]:
    sim = simulation(scene(cells), uhlmann)
    base = steady(sim)
    k = base[0] / (6.0 * math.pi * sim.scene.fluid.dynamic_viscosity * 0.5e-3 * 1e-3)
    state = {k: np.array(v, copy=True) for k, v in sim.state_arrays().items()}
    dt = sim.derived.dt
    rows = []
    for r in RATIOS:
        sim.load_state(state)
        sim.derived = dataclasses.replace(sim.derived, time_limit=sim.t + r * dt)
        sim.step()
        ratio = reported(sim) / base
        rows.append(f"| {'Uhlmann' if uhlmann else 'tau'} | {cells} | {r:g} | {k:.4f} | "
                    f"{ratio[0]:.6f} | {base[1]:.1f} | {ratio[1]:.6f} |")
    return rows


def start_up(cells: int, uhlmann: bool) -> list[str]:
    dt = scene(cells).derived().dt
    rows = []
    for f in (1.0, 0.5, 0.25):
        sim = simulation(scene(cells, f * dt), uhlmann)
        sim.step()
        first = reported(sim)
        impulse = first * sim.dt
        while sim.t < 8.0 * dt * (1.0 - 1e-9):
            sim.step()
        rows.append(f"| {'Uhlmann' if uhlmann else 'tau'} | {cells} | {f:g} dt | "
                    f"{first[0]:.4e} | {impulse[0]:.4e} | "
                    f"{first[1]:.0f} | {impulse[1]:.4e} | {reported(sim)[1]:.0f} |")
    return rows


def main() -> None:
    lines = ["# Frames against the length of the step that reached them", "",
             "Command: `.venv/bin/python benchmarks/step_length.py` (2-core machine). Scene: "
             "shared/scenes/stokes_array.toml (fixed sphere, periodic box, Re = 1).", "",
             "## One step of r dt after the steady state at dt", "",
             "| forcing | cells / d | r | steady K | F_x / steady | steady dp/dx (Pa/m) | "
             "dp/dx / steady |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for cells in (8, 12):
        for uhlmann in (True, False):
            lines += short_steps(cells, uhlmann)
            print(lines[-1], flush=True)
    lines += ["", "K = F_x / (6 pi mu a U) (this box: phi = 0.065). Uhlmann's forcing (one "
              "iteration, target U_d every stage) leaves at the markers a slip proportional to "
              "the stage length, which the next stage removes whatever its own length; the "
              "slip and the stage forces then follow the RK3 stage lengths, the internal-fluid "
              "term I_k - I_{k-1} carries the previous stage's pressure correction, and the "
              "flow-rate control's body force takes the forcing's momentum stage by stage. At "
              "a constant dt this cycles out (the steady values do not depend on dt), across a "
              "change of dt it does not. With the slip relaxed at a fixed rate (tau) the "
              "steady state is the same in every stage, the pressure correction vanishes, and "
              "one step of any length reports the steady values.", "",
              "## Start-up from the developed flow (the plug through the sphere at rest)", "",
              "| forcing | cells / d | dt | F_x of step 1 (N) | F_x dt (N s) | "
              "dp/dx of step 1 (Pa/m) | dp/dx dt (Pa s/m) | dp/dx at t = 8 dt (Pa/m) |",
              "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for uhlmann in (True, False):
        lines += start_up(8, uhlmann)
    lines += ["", "The first step stops the plug that flows through the sphere at rest: an "
              "impulse (F_x dt and dp/dx dt change by a few per cent from dt to dt / 4, the "
              "added-mass and internal-fluid impulse of the shock start), so the first frame "
              "reports that impulse over dt, as the mean force over a step that holds a delta "
              "must. This is the physics of an impulsive start, not the fault of a short step "
              "(where the steady state holds no impulse at all), and the relaxed forcing does "
              "not change it; a few steps later the pressure gradient no longer depends on dt.",
              ""]
    out = ROOT / "docs" / "validation_steps.md"
    out.write_text("\n".join(lines))
    print(out.read_text())


if __name__ == "__main__":
    main()
