"""Where Numba keeps the compiled kernels: one folder for the CLI, the server and its workers.

The folder is ``NUMBA_CACHE_DIR`` when that is set; otherwise ``.cache/numba`` of the source
checkout the engine is imported from (the editable install of ``scripts/setup.sh``), and for an
installed package the user's cache folder, ``$XDG_CACHE_HOME/pipebed/numba`` (``~/.cache``
without XDG_CACHE_HOME). It is written into the environment before Numba compiles anything, so
the worker processes that the server spawns inherit it, and every entry point (``pipebed run``,
``pipebed serve``, ``pipebed compile``, a notebook) reads and fills the same cache.

Inside that folder the kernels live in ``src-<stamp>``, the stamp a hash of the engine's kernel
sources and the Numba version (``source_stamp``). Numba checks only the file that defines a
kernel, so a kernel inlining a function of another file (the contact kernels call the force laws
of ``contacts/laws.py``) would otherwise load its old machine code after that file changed, and
give the old answer without a word. A new stamp compiles afresh; the newest ``KEEP`` folders stay.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import sys
from importlib.metadata import version
from pathlib import Path

ENV = "NUMBA_CACHE_DIR"
PREFIX = "src-"
KEEP = 4
"""How many ``src-*`` folders (source versions) a cache keeps."""
ENGINE = Path(__file__).resolve().parent


def source_stamp() -> str:
    """A hash of every engine module that defines Numba kernels, and of the Numba version."""
    digest = hashlib.sha256(version("numba").encode())
    for path in sorted(ENGINE.rglob("*.py")):
        text = path.read_bytes()
        if b"njit" in text:
            digest.update(path.relative_to(ENGINE).as_posix().encode() + b"\0" + text)
    return digest.hexdigest()[:16]


def kernel_folder(base: Path) -> Path:
    """``base/src-<stamp>`` (``base`` itself stripped of a ``src-*`` part that a parent process
    passed on), the older source versions beyond ``KEEP`` removed."""
    if base.name.startswith(PREFIX):
        base = base.parent
    folder = base / f"{PREFIX}{source_stamp()}"
    folder.mkdir(parents=True, exist_ok=True)
    folder.touch()
    old = sorted((p for p in base.glob(f"{PREFIX}*") if p.is_dir() and p != folder),
                 key=lambda p: p.stat().st_mtime, reverse=True)
    for stale in old[KEEP - 1:]:
        shutil.rmtree(stale, ignore_errors=True)
    return folder


def default_cache_dir() -> Path:
    """The cache folder used when ``NUMBA_CACHE_DIR`` is not set."""
    checkout = Path(__file__).resolve().parents[1]
    if (checkout / "pyproject.toml").is_file() and os.access(checkout, os.W_OK):
        return checkout / ".cache" / "numba"
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "pipebed" / "numba"


def configure_cache() -> Path:
    """Set ``NUMBA_CACHE_DIR`` to the kernel folder of this source version (``kernel_folder``
    of the given ``NUMBA_CACHE_DIR`` or of ``default_cache_dir``) and return it.

    Numba rereads its configuration from the environment before each compilation; when it was
    imported before the engine, its configuration is reloaded here so that the kernels defined
    afterwards (with ``cache=True``) locate their cache in this folder.
    """
    path = kernel_folder(Path(os.environ.get(ENV) or default_cache_dir()))
    os.environ[ENV] = str(path)
    if "numba" in sys.modules:
        from numba.core import config

        config.reload_config()
    return path
