"""Scenes on the client side: any scene form as a dict, and ``key.path`` values set in it."""

from __future__ import annotations

import copy
import json
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from pipebed.keypaths import set_values

SceneLike = Any  # engine.Scene, a dict, or the path of a TOML / JSON file


def scene_dict(scene: SceneLike) -> dict[str, Any]:
    """Any scene form as a plain dict (an ``engine.Scene`` is dumped the way it is stored)."""
    if hasattr(scene, "model_dump"):
        return scene.model_dump(mode="json", exclude_none=True)
    if isinstance(scene, Mapping):
        return copy.deepcopy(dict(scene))
    path = Path(scene)
    if path.suffix.lower() == ".json":
        return json.loads(path.read_text())
    return tomllib.loads(path.read_text())


def with_values(data: dict[str, Any], params: Mapping[str, Any]) -> dict[str, Any]:
    """A copy of ``data`` with ``key.path`` values set (integer parts index lists): the rule of
    the CLI's ``--set`` (``pipebed.keypaths``, which the client shares without the engine)."""
    return set_values(data, params)
