"""Shared fixtures: the repository's scene files, and the contract's scenes beside the repository.

``scenes_dir`` is the repository's own ``scenes/`` (always present). ``shared_scenes_dir`` is the
contract's ``../shared/scenes`` next to the checkout; only the tests of the contract itself use
it, and they skip when the checkout stands alone.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("NUMBA_NUM_THREADS", "2")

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
