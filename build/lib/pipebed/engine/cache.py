"""Where Numba keeps the compiled kernels: one folder for the CLI, the server and its workers.

The folder is ``NUMBA_CACHE_DIR`` when that is set; otherwise ``.cache/numba`` of the source
checkout the engine is imported from (the editable install of ``scripts/setup.sh``), and for an
installed package the user's cache folder, ``$XDG_CACHE_HOME/pipebed/numba`` (``~/.cache``
without XDG_CACHE_HOME). It is written into the environment before Numba compiles anything, so
the worker processes that the server spawns inherit it, and every entry point (``pipebed run``,
``pipebed serve``, ``pipebed compile``, a notebook) reads and fills the same cache.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

ENV = "NUMBA_CACHE_DIR"


def default_cache_dir() -> Path:
    """The cache folder used when ``NUMBA_CACHE_DIR`` is not set."""
    checkout = Path(__file__).resolve().parents[1]
    if (checkout / "pyproject.toml").is_file() and os.access(checkout, os.W_OK):
        return checkout / ".cache" / "numba"
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "pipebed" / "numba"


def configure_cache() -> Path:
    """Set ``NUMBA_CACHE_DIR`` (unless given) and return the folder in use.

    Numba rereads its configuration from the environment before each compilation; when it was
    imported before the engine, its configuration is reloaded here so that the kernels defined
    afterwards (with ``cache=True``) locate their cache in this folder.
    """
    path = os.environ.get(ENV) or str(default_cache_dir())
    os.environ[ENV] = path
    if "numba" in sys.modules:
        from numba.core import config

        config.reload_config()
    return Path(path)
