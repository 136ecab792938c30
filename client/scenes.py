"""Scenes on the client side: any scene form as a dict, and ``key.path`` values set in it."""

from __future__ import annotations

import copy
import json
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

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
    ``engine.scene.set_values`` (the CLI's ``--set``), restated so that the client does not
    import the engine; tests/test_client.py checks that the two agree."""
    out = copy.deepcopy(data)
    for key, value in params.items():
        *parents, last = key.split(".")
        node: Any = out
        for part in parents:
            node = node[int(part)] if isinstance(node, list) else node.setdefault(part, {})
        if isinstance(node, list):
            node[int(last)] = value
        else:
            node[last] = value
    return out
