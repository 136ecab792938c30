"""pipebed engine: particle-resolved pipe flows with beds of spheres of two sizes."""

import os

# OpenMP's idle threads sleep at once instead of spinning: FFTW's threads (the pyfftw wheel's
# libgomp) and Numba's take turns every stage, and a runtime still spinning holds the cores that
# the other's next parallel region needs. Read when a runtime starts, so set before pyfftw and
# Numba's threads load; a value the user set wins (docs/performance.md, bench_omp_wait.py).
os.environ.setdefault("GOMP_SPINCOUNT", "0")

from pipebed import __version__  # noqa: E402 (one version, pipebed/__init__.py)

# The kernel cache is chosen before any kernel is defined (engine/cache.py).
from .cache import configure_cache  # noqa: E402

CACHE_DIR = configure_cache()

from .run import Cancelled, Progress, run  # noqa: E402
from .scene import Scene, apply_overrides  # noqa: E402
from .simulation import Simulation, SimulationError  # noqa: E402
from .store import StoreExists  # noqa: E402

__all__ = ["CACHE_DIR", "Cancelled", "Progress", "Scene", "Simulation", "SimulationError",
           "StoreExists", "__version__", "apply_overrides", "run"]
