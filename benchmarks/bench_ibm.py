"""Cost of the particle IBM per RK stage against the particle-free fluid stage (paper case 3).

Case 3 at 16 cells per large diameter: a 96 x 96 x 320 grid, 112 large spheres (d = 16 dx) and
240 small ones (d = 8 dx) placed at random in the pipe. Times (median and minimum of
``--repeat`` calls):
  - the fluid stage: one particle-free ``Simulation.step`` divided by three;
  - the particle stage as ``Simulation`` runs it (``ParticleModel.begin_stage`` with its
    slip time, then ``ParticleModel.stage``: markers, interpolation, forcing, spreading, ghosts,
    (30)-(33), particle update; no contacts) and each kernel alone;
  - the race-free slab-coloured spreading against the same kernel run on one slab (one thread).

With ``--baseline REV`` the IBM modules of git revision REV (``engine/ibm/*.py``) are loaded
as a second package and every row is timed for both, the two calls alternated, so that the
ratio old / new comes from the same process on the same (shared, noisy) machine:

    NUMBA_NUM_THREADS=2 .venv/bin/python benchmarks/bench_ibm.py [--repeat 5] [--baseline REV]

With ``--steps N`` it times instead the full step of case 3 (all models: contacts,
lubrication, pipe wall, flow-rate control) as ``Simulation`` runs it, N steps after two
warm-up steps, and splits the particles' share of each RK stage: ``begin_stage`` (booked under
advection_diffusion by ``Simulation.stage``), each IBM kernel of ``stage`` and the particle
update (``engine.contacts.advance``); with ``--baseline REV`` a second ``Simulation`` runs
the IBM and contact packages of REV (``engine/contacts/*.py`` loaded the same way), the two
simulations stepped in turn:

    NUMBA_NUM_THREADS=2 .venv/bin/python benchmarks/bench_ibm.py --steps 5 [--baseline REV]
"""

from __future__ import annotations

import argparse
import importlib
import os
import platform
import statistics
import subprocess
import sys
import time
import tomllib
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

import numba
import numpy as np
from numba.core import config

from pipebed.engine import ibm, rk3
from pipebed.engine.placement import random_positions
from pipebed.engine.rigid import Geometry, Particles
from pipebed.engine.scene import Scene
from pipebed.engine.simulation import Simulation

ROOT = Path(__file__).resolve().parents[1]
SCENE = ROOT / "scenes" / "case3.toml"
PACKAGES = {"ibm": ("kernels", "integrals", "model", "__init__"),
            "contacts": ("diagnostics", "forces", "integration", "jit", "laws", "neighbours",
                         "state", "__init__")}
KERNELS = ("place_markers", "marker_slabs", "sort_into_slabs", "counting_sort", "near_boundary",
           "kept_shares", "interpolate", "interpolate_pair", "marker_forces", "spread",
           "refresh_ghosts", "refresh_near_ghosts", "marker_moments", "internal_integrals",
           "advance")


def load_baseline(rev: str, package: str = "ibm") -> ModuleType:
    """The ``engine/<package>`` package (``ibm`` or ``contacts``) of git revision ``rev``,
    imported as ``<package>_<sha>`` from ``.cache/ibm_baseline`` (kept, so its kernels stay in
    the Numba cache between runs); an IBM baseline imports the contacts baseline of the same
    revision."""
    sha = subprocess.run(["git", "rev-parse", rev], cwd=ROOT, check=True, capture_output=True,
                         text=True).stdout.strip()
    name = f"{package}_{sha[:10]}"
    base = ROOT / ".cache" / "ibm_baseline"
    folder = base / name
    folder.mkdir(parents=True, exist_ok=True)
    if package == "ibm":
        load_baseline(rev, "contacts")
    for module in PACKAGES[package]:
        text = subprocess.run(["git", "show", f"{sha}:engine/{package}/{module}.py"], cwd=ROOT,
                              check=True, capture_output=True, text=True).stdout
        target = folder / f"{module}.py"
        for pkg in PACKAGES:
            for prefix in (f"pipebed.engine.{pkg}.", f"..{pkg}."):
                text = text.replace(prefix, f"{pkg}_{sha[:10]}.")
        if not target.is_file() or target.read_text() != text:
            target.write_text(text)
    if str(base) not in sys.path:
        sys.path.insert(0, str(base))
    # its own Numba cache folder: the engine's is renamed whenever an engine kernel changes
    saved = config.CACHE_DIR
    config.CACHE_DIR = str(base / "numba")
    try:
        return importlib.import_module(name)
    finally:
        config.CACHE_DIR = saved


def _timed(module: ModuleType, name: str, spent: dict[str, float]) -> None:
    """Replace ``module.name`` by a wrapper that adds its wall time to ``spent[name]``."""
    fn = getattr(module, name)

    def wrapper(*args: Any) -> object:
        t0 = time.perf_counter()
        out = fn(*args)
        spent[name] = spent.get(name, 0.0) + time.perf_counter() - t0
        return out

    setattr(module, name, wrapper)


def full_step(pkg: ModuleType, scene: Scene) -> tuple[Simulation, dict[str, float]]:
    """A ``Simulation`` of ``scene`` whose particles run the IBM package ``pkg`` (its model
    module's kernels and ``advance`` wrapped by ``_timed``; ``begin_stage`` timed as well, and
    the kernel time inside it as ``begin kernels``), and the dict of seconds spent per part."""
    spent: dict[str, float] = {}
    model_module = pkg.model
    for name in KERNELS:
        if hasattr(model_module, name):
            _timed(model_module, name, spent)

    class Sim(Simulation):
        def _particle_model_class(self) -> Any:
            return model_module.ParticleModel

    sim = Sim(scene)
    model = sim.particle_model
    begin = model.begin_stage

    def timed_begin(u: np.ndarray, v: np.ndarray, w: np.ndarray) -> None:
        inner = sum(spent.get(k, 0.0) for k in KERNELS)
        t0 = time.perf_counter()
        begin(u, v, w)
        spent["begin_stage"] = spent.get("begin_stage", 0.0) + time.perf_counter() - t0
        spent["begin kernels"] = (spent.get("begin kernels", 0.0)
                                  + sum(spent.get(k, 0.0) for k in KERNELS) - inner)

    model.begin_stage = timed_begin  # type: ignore[method-assign]
    return sim, spent


def step_table(scene_path: Path, steps: int, baseline: str | None) -> None:
    """The full case-3 step, old and new stepped in turn (``--steps``)."""
    scene = Scene.from_file(scene_path, ["run.steps=1000000"])
    packages = {"new": ibm} if baseline is None else {"old": load_baseline(baseline),
                                                      "new": ibm}
    runs = {}
    for label, pkg in packages.items():
        sim, spent = full_step(pkg, scene)
        sim.run_steps(2)
        runs[label] = (sim, spent, [0.0])
    for sim, spent, _ in runs.values():
        sim.timers.clear()
        spent.clear()
    for _ in range(steps):
        for sim, _, wall in runs.values():
            t0 = time.perf_counter()
            sim.step()
            wall[0] += time.perf_counter() - t0
    sim = next(iter(runs.values()))[0]
    n_cells = sim.grid.n_cells
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"numba threads {numba.get_num_threads()}, load average {os.getloadavg()[0]:.1f}")
    print(f"grid {sim.grid.shape}, {len(sim.particles)} particles, "
          f"{sim.particle_model.X.shape[0]} markers, {steps} steps each after 2 warm-up steps")
    cols = list(runs)
    print("| part | " + " | ".join(f"{c}: ns/cell/step" for c in cols) + " | "
          + " | ".join(f"{c}: ms a stage" for c in cols) + " |")
    print("| --- |" + " ---: |" * (2 * len(cols)))

    def row(label: str, values: list[float]) -> None:
        per_step = [v / steps for v in values]
        print(f"| {label} | " + " | ".join(f"{1e9 * v / n_cells:.1f}" for v in per_step) + " | "
              + " | ".join(f"{1e3 * v / 3:.2f}" for v in per_step) + " |")

    row("whole step", [wall[0] for _, _, wall in runs.values()])
    for part in sorted({k for sim, _, _ in runs.values() for k in sim.timers}):
        row(f"timer {part}", [s.timers.get(part, 0.0) for s, _, _ in runs.values()])
    row("particles: begin_stage + particles timer",
        [spent.get("begin_stage", 0.0) + s.timers["particles"] for s, spent, _ in runs.values()])
    for part in ("begin_stage", *KERNELS):
        values = [spent.get(part, 0.0) for _, spent, _ in runs.values()]
        if any(values):
            row(f"- {part}", values)
    kernels = [sum(spent.get(k, 0.0) for k in KERNELS) - spent.get("begin kernels", 0.0)
               for _, spent, _ in runs.values()]
    row("- rest of stage (Python, small arrays)",
        [s.timers["particles"] - k for (s, _, _), k in zip(runs.values(), kernels, strict=True)])


def _times(fns: list[Callable[[], object]], repeat: int) -> list[tuple[float, float]]:
    """Median and minimum time of each function, the functions called in turn in every round
    (on a loaded machine the minimum is the steadier of the two)."""
    for fn in fns:
        fn()
    times: list[list[float]] = [[] for _ in fns]
    for _ in range(repeat):
        for fn, t in zip(fns, times, strict=True):
            t0 = time.perf_counter()
            fn()
            t.append(time.perf_counter() - t0)
    return [(statistics.median(t), min(t)) for t in times]


def _kernels(pkg: Any, model: Any, fields: tuple[np.ndarray, ...], pos: np.ndarray,
             zdt: float, shape: tuple[int, int, int]) -> dict[str, Callable[[], object]]:
    """The rows of the table for one IBM package and its model."""
    m = model
    u, v, w = fields
    mom, ang = np.empty_like(pos), np.empty_like(pos)
    n_slabs = m._slab_start.size - 1
    serial_start = np.array([0, m.X.shape[0]], dtype=np.int64)
    order = np.arange(m.X.shape[0], dtype=np.int64)
    hints = (m._spheres,) if hasattr(m, "_spheres") else ()  # the model's cache hints, if any

    def stage() -> None:
        m.begin_stage(u, v, w)
        m.stage(u, v, w, 0, zdt)

    def ghosts() -> None:
        # as the package's model does it: three fields at once over the flagged markers (the
        # flags once a stage), or one call per field
        if hasattr(pkg, "refresh_near_ghosts"):
            pkg.near_boundary(m.X, m.dx, m.origin, m._shape, m._near_boundary)
            pkg.refresh_near_ghosts(u, v, w, m.X, m._near_boundary, m.dx, m.origin, m.periodic)
            return
        for c, f in enumerate(fields):
            pkg.refresh_ghosts(f, m.X, m.dx, m.origin[c], m.periodic)

    def sort() -> None:
        if hasattr(pkg, "counting_sort"):
            pkg.marker_slabs(m.X, m._axis, m.dx, shape[m._axis], int(m.periodic[m._axis]),
                             n_slabs, m._slab)
            pkg.counting_sort(m._slab, m._order, m._slab_start)
            return
        pkg.sort_into_slabs(m.X, m._axis, m.dx, shape[m._axis], int(m.periodic[m._axis]),
                            n_slabs, m._order, m._slab_start)

    return {
        "particle stage (begin_stage + stage)": stage,
        "place + sort markers": lambda: (pkg.place_markers(pos, m.owner, m.offset, m.X), sort()),
        "kept shares": lambda: pkg.kept_shares(
            m.X, m.dx, m._shape, m.origin, m.periodic, m._solid, m._near, m._use_solid, m._kept,
            m._kept_moment),
        "interpolate (3 components)": lambda: pkg.interpolate(
            u, v, w, m.X, m.dx, m.origin, m.periodic, m._U, *hints),
        "marker forces": lambda: pkg.marker_forces(
            m._U, m._U_from, 0.5, m.offset, m.owner, m.particles.velocity,
            m.particles.angular_velocity, 1.0 / zdt, m._F, m.marker_force),
        "spread, slab-coloured, parallel": lambda: pkg.spread(
            u, v, w, m.X, m._F, m.dV, 0.0, m.dx, m.origin, m.periodic, m._order, m._slab_start),
        "spread, one slab (serial)": lambda: pkg.spread(
            u, v, w, m.X, m._F, m.dV, 0.0, m.dx, m.origin, m.periodic, order, serial_start),
        "refresh ghosts (3 fields; new: with the boundary flags)": ghosts,
        "marker moments (30), (31)": lambda: pkg.marker_moments(
            m.marker_force, m.dV, m.offset, m.first, m._kept, m._kept_moment, m._ibm_force,
            m._ibm_torque),
        "internal integrals (32), (33)": lambda: pkg.internal_integrals(
            u, v, w, pos, m.radius, m.dx, m.origin, m.periodic, mom, ang),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", type=Path, default=SCENE)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--baseline", default=None,
                        help="git revision whose engine/ibm is timed alongside, alternated")
    parser.add_argument("--steps", type=int, default=0,
                        help="time N full steps of the scene (all models) instead")
    args = parser.parse_args()
    if args.steps:
        step_table(args.scene, args.steps, args.baseline)
        return

    data = tomllib.loads(args.scene.read_text())
    scene = Scene.model_validate(data)
    d = scene.derived()
    bare = {k: v for k, v in data.items() if k not in ("species", "particles")}
    bare["numerics"] = {"dx": d.dx, "dt": d.dt}
    bare["run"] = {"steps": 1000}
    sim = Simulation(Scene.model_validate(bare))
    grid = sim.grid
    ((step, _),) = _times([sim.step], args.repeat)
    fluid_stage = step / 3.0

    dom = scene.domain
    geometry = Geometry.pipe(dom.length, dom.width, dom.diameter)
    names = [s.name for s in scene.species]
    pos, species = random_positions(geometry, [s.diameter for s in scene.species],
                                    [d.counts_random[n] for n in names], seed=1)
    radius = np.array([0.5 * scene.species[s].diameter for s in species])
    zdt = rk3.ZETA[0] * d.dt
    pos_c = np.ascontiguousarray(pos)
    packages = {"new": ibm}
    if args.baseline is not None:
        packages = {"old": load_baseline(args.baseline), "new": ibm}
    rows: dict[str, list[Callable[[], object]]] = {}
    model = None
    for pkg in packages.values():
        particles = Particles.create(pos, radius, 2500.0, species)
        model = pkg.ParticleModel(grid, particles, rho_f=scene.fluid.density,
                                  nu=scene.fluid.kinematic_viscosity, gravity=scene.gravity,
                                  forcing_iterations=d.forcing_iterations, slip_time=d.dt / 3.0)
        fields = (sim.u.copy(), sim.v.copy(), sim.w.copy())
        for name, fn in _kernels(pkg, model, fields, pos_c, zdt, grid.shape).items():
            rows.setdefault(name, []).append(fn)
    timed = {name: _times(fns, args.repeat) for name, fns in rows.items()}

    assert model is not None
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"numba threads {numba.get_num_threads()}, load average {os.getloadavg()[0]:.1f}")
    print(f"grid {grid.shape}, {len(pos)} particles "
          f"({', '.join(f'{d.counts_random[n]} {n}' for n in names)}), "
          f"{model.X.shape[0]} markers (per particle: {sorted(set(model.n_markers.tolist()))}), "
          f"{model._slab_start.size - 1} slabs, forcing iterations {d.forcing_iterations}")
    cols = list(packages)
    pair = len(cols) == 2
    head = " | ".join(f"{c} ms (median, min)" for c in cols)
    extra = " old / new (median, min) |" if pair else ""
    print(f"| part | {head} | new vs fluid stage |{extra}")
    print("| --- |" + " ---: |" * (len(cols) + 1 + pair))
    print("| fluid stage (step / 3, no particles) | "
          + " | ".join(f"{1e3 * fluid_stage:.1f}" for _ in cols) + " | 100 % |"
          + (" - |" if pair else ""))
    for name, ts in timed.items():
        ratio = f" {ts[0][0] / ts[1][0]:.2f}, {ts[0][1] / ts[1][1]:.2f} |" if pair else ""
        label = name if name.startswith("particle stage") else f"- {name}"
        print(f"| {label} | " + " | ".join(f"{1e3 * med:.1f}, {1e3 * low:.1f}" for med, low in ts)
              + f" | {100 * ts[-1][0] / fluid_stage:.1f} % |{ratio}")

if __name__ == "__main__":
    main()
