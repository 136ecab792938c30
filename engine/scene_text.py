"""A scene document as text: parsing TOML or JSON, ``key.path=value`` overrides (the CLI's
``--set``), and validation errors as ``key.path: message`` lines."""

from __future__ import annotations

import json
import tomllib
from typing import Any, Literal

from pydantic import ValidationError

from pipebed.keypaths import set_values


def parse_text(text: str, fmt: Literal["toml", "json"]) -> Any:
    """A scene document's data; a nesting too deep to parse is a ValueError like bad syntax.
    JSON's NaN and Infinity literals are refused here (numbers like 1e999 become infinity and
    are refused by the model)."""
    try:
        if fmt == "toml":
            return tomllib.loads(text)
        return json.loads(text, parse_constant=_not_a_number)
    except RecursionError as exc:
        raise ValueError("the document is nested too deeply") from exc


def _not_a_number(name: str) -> float:
    raise ValueError(f"{name} is not a number a scene may hold")


def apply_overrides(data: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Apply ``key.path=value`` overrides (value parsed as TOML, else taken as a string)."""
    values: dict[str, Any] = {}
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"override {item!r} is not of the form key.path=value")
        try:
            values[key.strip()] = tomllib.loads(f"v = {raw.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            values[key.strip()] = raw.strip()
    return set_values(data, values)


def format_errors(exc: ValidationError) -> list[str]:
    """One line per error: ``key.path: message``."""
    lines = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"] if p not in ("pipe", "box", "periodic"))
        lines.append(f"{loc or '(scene)'}: {err['msg']}")
    return lines
