"""Compile every kernel ahead of the first job (``pipebed compile``).

Numba compiles a kernel on its first call and keeps it in the cache folder of ``engine.cache``;
the first run on a new machine, or after the code changed, spends minutes there. This module runs
a few tiny scenes, a few steps each, that between them take every code path of the engine: the
pipe with two species, contacts, lubrication and a settled start; the particle-free pipe; the
closed box of a wall impact; the periodic box with a fixed sphere; each in float64 and in
float32 (``numerics.precision``: the kernels that touch the fluid fields compile a float32
signature of their own). Afterwards a job loads its kernels from the cache in seconds.
``tests/test_startup.py`` checks that running the scenes of ``scenes/`` after this, in either
precision, adds no kernel signature.
"""

from __future__ import annotations

import multiprocessing
import tempfile
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

from .cache import configure_cache
from .run import run
from .scene import Scene

_SPHERES = [{"name": "large", "diameter": 1.0e-3, "density": 2500.0, "count": 2},
            {"name": "small", "diameter": 0.5e-3, "density": 2500.0, "count": 3}]
_RUN = {"steps": 3, "output_interval": 1e-4, "field_interval": 1e-4, "seed": 1}

WARMUP_SCENES: dict[str, dict[str, Any]] = {
    "pipe_settled_bed": {
        "name": "warmup_pipe", "gravity": [0.0, 0.0, -9.81],
        "fluid": {"density": 1000.0, "kinematic_viscosity": 1e-6},
        "domain": {"kind": "pipe", "diameter": 3e-3, "length": 3e-3, "box_width": 3.5e-3},
        "flow": {"bulk_velocity": 0.05}, "species": _SPHERES,
        "collisions": {"lubrication": True},
        "numerics": {"cells_per_diameter": 8, "dt": 5e-5, "particle_substeps": 4},
        "run": {**_RUN, "initial": "settled"},
    },
    "pipe_random_cfl": {
        "name": "warmup_pipe_random", "gravity": [0.0, 0.0, -9.81],
        "fluid": {"density": 1000.0, "kinematic_viscosity": 1e-6},
        "domain": {"kind": "pipe", "diameter": 3e-3, "length": 3e-3, "box_width": 3.5e-3},
        "flow": {"bulk_velocity": 0.05}, "species": _SPHERES,
        "numerics": {"cells_per_diameter": 8, "cfl": 0.5, "particle_substeps": 4},
        "run": _RUN,
    },
    "pipe_without_particles": {
        "name": "warmup_poiseuille",
        "fluid": {"density": 1000.0, "kinematic_viscosity": 1e-5},
        "domain": {"kind": "pipe", "diameter": 2e-3, "length": 5e-4, "box_width": 2.5e-3},
        "flow": {"bulk_velocity": 0.1},
        "numerics": {"dx": 1.25e-4, "cfl": 0.5},
        "run": _RUN,
    },
    "closed_box_impact": {
        "name": "warmup_bounce", "gravity": [0.0, 0.0, -9.81],
        "fluid": {"density": 1000.0, "kinematic_viscosity": 1e-4},
        "domain": {"kind": "box", "size": [3e-3, 3e-3, 4e-3],
                   "walls": ["x-", "x+", "y-", "y+", "z-", "z+"]},
        "species": [{"name": "ball", "diameter": 1e-3, "density": 8000.0}],
        "particles": [{"species": "ball", "position": [1.5e-3, 1.5e-3, 6.2e-4],
                       "velocity": [0.0, 0.0, -0.5]}],
        "numerics": {"cells_per_diameter": 8, "cfl": 0.3, "particle_substeps": 4},
        "run": _RUN,
    },
    "periodic_fixed_sphere": {
        "name": "warmup_stokes_array", "gravity": [0.0, 0.0, 0.0],
        "fluid": {"density": 1000.0, "kinematic_viscosity": 1e-3},
        "domain": {"kind": "periodic", "size": [2.5e-3, 2.5e-3, 2.5e-3]},
        "flow": {"bulk_velocity": 1e-3},
        "species": [{"name": "sphere", "diameter": 1e-3, "density": 2500.0}],
        "particles": [{"species": "sphere", "position": [1.25e-3, 1.25e-3, 1.25e-3],
                       "fixed": True}],
        "numerics": {"cells_per_diameter": 8, "cfl": 0.5},
        "run": _RUN,
    },
}


PRECISIONS = ("float64", "float32")
"""The precisions the warm-up compiles for (``numerics.precision``)."""


def compile_kernels(report: Callable[[str, float], None] | None = None,
                    jobs: int = 1) -> dict[str, float]:
    """Run each warm-up scene in each precision into a scratch store; returns the wall seconds
    of each (``name`` for float64, ``name/float32``).

    The first call on a machine compiles (minutes); later calls load the cache (seconds). With
    ``jobs`` > 1 the precisions run in that many spawned processes at once, writing one cache:
    their kernels are compiled apart (the float32 ones have signatures of their own), so two
    cores compile in 0.56 of the time (177 s against 317 s on the 2-core AMD machine of
    docs/performance.md); each precision's lines are reported once it is done. With one job the
    kernels also end up loaded in this process.
    """
    configure_cache()
    seconds: dict[str, float] = {}
    with tempfile.TemporaryDirectory(prefix="pipebed-compile-") as scratch:
        if jobs <= 1:
            for precision in PRECISIONS:
                seconds.update(_compile_precision(precision, scratch, report))
            return seconds
        context = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(min(jobs, len(PRECISIONS)), mp_context=context) as pool:
            futures = [pool.submit(_compile_precision, p, scratch) for p in PRECISIONS]
            for future in as_completed(futures):
                for key, value in future.result().items():
                    seconds[key] = value
                    if report is not None:
                        report(key, value)
    return seconds


def _compile_precision(precision: str, scratch: str,
                       report: Callable[[str, float], None] | None = None) -> dict[str, float]:
    """The warm-up scenes in one precision (``compile_kernels``)."""
    configure_cache()
    seconds: dict[str, float] = {}
    for name, data in WARMUP_SCENES.items():
        key = name if precision == "float64" else f"{name}/{precision}"
        numerics = {**data["numerics"], "precision": precision}
        start = time.perf_counter()
        run(Scene.model_validate({**data, "numerics": numerics}),
            Path(scratch) / f"{name}_{precision}.zarr")
        seconds[key] = time.perf_counter() - start
        if report is not None:
            report(key, seconds[key])
    return seconds


__all__ = ["PRECISIONS", "WARMUP_SCENES", "compile_kernels"]
