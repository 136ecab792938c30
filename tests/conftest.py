"""Shared fixtures: the contract's scene files and small scene builders."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("NUMBA_NUM_THREADS", "2")

SHARED = Path(__file__).resolve().parents[2] / "shared"
SCENES = SHARED / "scenes"


@pytest.fixture(scope="session")
def scenes_dir() -> Path:
    if not SCENES.is_dir():
        pytest.fail(f"the contract's scenes are missing: {SCENES}")
    return SCENES
