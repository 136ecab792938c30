"""``key.path`` values in a scene document, shared by the engine (the CLI's ``--set``) and the
client (sweeps), which must not import the engine."""

from __future__ import annotations

import copy
from collections.abc import Mapping
from typing import Any


def set_values(data: Mapping[str, Any], values: Mapping[str, Any]) -> dict[str, Any]:
    """A copy of ``data`` with ``key.path`` entries set; integer parts index lists
    (``species.0.diameter``), missing tables are created."""
    out = copy.deepcopy(dict(data))
    for key, value in values.items():
        *parents, last = key.strip().split(".")
        node: Any = out
        for part in parents:
            node = node[int(part)] if isinstance(node, list) else node.setdefault(part, {})
        if isinstance(node, list):
            node[int(last)] = value
        else:
            node[last] = value
    return out
