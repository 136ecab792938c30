"""Shared fixtures: the repository's scene files, and the contract's scenes beside the repository.

The tests of engine/cuda run under Numba's CUDA simulator (no GPU needed) unless
PIPEBED_TEST_GPU=1 asks for the real device (benchmarks/gpu_check.sh).

``scenes_dir`` is the repository's own ``scenes/`` (always present). ``shared_scenes_dir`` is the
contract's ``../shared/scenes`` next to the checkout; only the tests of the contract itself use
it, and they skip when the checkout stands alone.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("NUMBA_NUM_THREADS", "2")
if os.environ.get("PIPEBED_TEST_GPU") != "1":
    # The CUDA path (engine/cuda) runs under Numba's CUDA simulator unless the real device is
    # asked for; numba reads this when it is first imported, so before any test module.
    os.environ["NUMBA_ENABLE_CUDASIM"] = "1"

REPO = Path(__file__).resolve().parents[1]
SCENES = REPO / "scenes"
SHARED_SCENES = REPO.parent / "shared" / "scenes"


@pytest.fixture(scope="session")
def scenes_dir() -> Path:
    return SCENES


@pytest.fixture(scope="session")
def shared_scenes_dir() -> Path:
    if not SHARED_SCENES.is_dir():
        pytest.skip(f"no contract beside the repository ({SHARED_SCENES})")
    return SHARED_SCENES
