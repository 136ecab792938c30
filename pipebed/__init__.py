"""pipebed: particle-resolved pipe flows with beds of spheres of two sizes, as a service.

One import name for the parts of the source tree: ``pipebed.engine`` (the solver),
``pipebed.server`` (the job service), ``pipebed.viewer`` (the 3D viewer), ``pipebed.client`` (the
Python client, ``from pipebed import Client``) and ``pipebed.cli`` (the ``pipebed`` command). The
client needs none of the engine's dependencies: ``pip install pipebed`` is the client,
``pipebed[server,viewer,plot,dask]`` the rest.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

__version__ = "0.1.0"

# In a source checkout the parts are the top-level folders engine/, server/, client/, viewer/ beside
# this one (an installed wheel holds them inside it): let the package find them there too.
_here = Path(__file__).resolve().parent
if not (_here / "engine").is_dir() and (_here.parent / "engine" / "__init__.py").is_file():
    __path__.append(str(_here.parent))  # noqa: F821 (the package's own search path)

_CLIENT_NAMES = {"Client", "Job", "Sweep", "SweepPoint", "sweep", "PipebedError"}


def __getattr__(name: str) -> Any:
    """``from pipebed import Client`` without importing the client on ``import pipebed``."""
    if name in _CLIENT_NAMES:
        from pipebed import client

        return getattr(client, name)
    raise AttributeError(f"module 'pipebed' has no attribute {name!r}")


def main(argv: list[str] | None = None) -> int:
    """The ``pipebed`` command (``pipebed.cli``); on a client-only install it says which extra
    to install instead of a traceback."""
    args = sys.argv[1:] if argv is None else argv
    if args[:1] == ["--version"]:
        print(f"pipebed {__version__}")
        return 0
    try:
        from pipebed.cli import main as cli_main
    except ModuleNotFoundError as exc:
        raise SystemExit(f"pipebed: this command needs the engine, and {exc.name!r} is not "
                         "installed: pip install 'pipebed[server]' (or '[all]')") from None
    return cli_main(args)


__all__ = sorted(_CLIENT_NAMES | {"__version__", "main"})
