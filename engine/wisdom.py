"""FFTW wisdom for the pressure solver's plans (engine/pressure.py, ``PLANNER``): the same plans,
so the same round-off, in a run resumed from its checkpoint and in every fresh run on a machine.

FFTW_MEASURE picks among candidate plans by timing them, so two processes may pick different
plans for one transform, and different plans round off differently. FFTW's wisdom records the
picks: planning again with that wisdom loaded gives the same plans without timing anything.
pyFFTW keeps one wisdom per process (``export_wisdom``, ``import_wisdom``, ``forget_wisdom``: a
tuple of three texts, for double, single and long double transforms), shared by all its plans
and keyed by each transform's sizes, strides, alignment, flags and thread count.

- Each set of plans keeps the process's wisdom as it was right after they were built; the
  checkpoint stores it (``Simulation.state_arrays``, key ``pressure.wisdom``, ``encode``), and
  a resumed run rebuilds its plans from it alone (``PlannedTransforms.replan``).
- The machine's wisdom file (``wisdom_path``): the first plans of a process import it, and
  plans that added to the process's wisdom write it back, atomically. Its first line names the
  machine; a file of another machine, or one that does not parse, is ignored and replaced. Two
  fresh runs on one machine so plan alike, and the second does not time anything.
"""

from __future__ import annotations

import os
import platform
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from .cache import PREFIX, default_cache_dir

try:
    import pyfftw
except ImportError:  # no plans, no wisdom (engine/pressure.py falls back to scipy.fft)
    pyfftw = None

Wisdom = tuple[bytes, bytes, bytes]

ENV = "PIPEBED_FFTW_WISDOM"
"""The machine's wisdom file, when set; set to the empty string, no file is read or written."""

FILE = "fftw-wisdom"
"""Its name in the cache folder (beside the kernels' ``src-*`` folders, engine/cache.py)."""

_read = False  # whether this process imported the machine's file


def wisdom_path() -> Path | None:
    """``$PIPEBED_FFTW_WISDOM``, else ``fftw-wisdom`` in pipebed's cache folder."""
    if ENV in os.environ:
        return Path(os.environ[ENV]) if os.environ[ENV] else None
    base = Path(os.environ.get("NUMBA_CACHE_DIR") or default_cache_dir())
    return (base.parent if base.name.startswith(PREFIX) else base) / FILE


def machine() -> bytes:
    """The wisdom file's first line: host, architecture, processor model and core count."""
    model = platform.processor()
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            model = next((line.split(":", 1)[1].strip() for line in f
                          if line.startswith("model name")), model)
    except OSError:
        pass
    text = f"pipebed fftw wisdom: {platform.node()} {platform.machine()} {model} {os.cpu_count()}"
    return text.replace("\n", " ").encode()


def encode(wisdom: Wisdom) -> np.ndarray:
    """The three texts as one uint8 array (NUL-separated: wisdom is text) for the checkpoint."""
    return np.frombuffer(b"\0".join(wisdom), dtype=np.uint8).copy()


def decode(data: bytes | np.ndarray) -> Wisdom | None:
    """``encode``'s inverse; None when ``data`` is not three texts."""
    raw = data if isinstance(data, bytes) else np.asarray(data, dtype=np.uint8).tobytes()
    parts = raw.split(b"\0")
    return (parts[0], parts[1], parts[2]) if len(parts) == 3 else None


def read_file(path: Path) -> Wisdom | None:
    """The wisdom in ``path``; None when it is missing, unreadable, of another machine or not
    three texts (FFTW itself refuses texts that do not parse, on import)."""
    try:
        header, _, body = path.read_bytes().partition(b"\n")
    except OSError:
        return None
    return decode(body) if header == machine() else None


def write_file(path: Path, wisdom: Wisdom) -> None:
    """Write ``wisdom`` to ``path`` atomically (a temporary file beside it, then renamed), so a
    process reading meanwhile sees the old file or the new one; a cache that cannot be written
    is left alone."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_bytes(machine() + b"\n" + b"\0".join(wisdom))
        os.replace(tmp, path)
    except OSError:
        tmp.unlink(missing_ok=True)


def before_planning() -> Wisdom:
    """Import the machine's wisdom file into the process (the first time only) and return the
    process's wisdom."""
    global _read
    if not _read:
        _read = True
        path = wisdom_path()
        saved = read_file(path) if path is not None else None
        if saved is not None:
            pyfftw.import_wisdom(saved)
    return pyfftw.export_wisdom()


def after_planning(before: Wisdom) -> Wisdom:
    """The process's wisdom now, written to the machine's file where planning added to it."""
    wisdom = pyfftw.export_wisdom()
    path = wisdom_path()
    if wisdom != before and path is not None:
        write_file(path, wisdom)
    return wisdom


@contextmanager
def alone(saved: Wisdom) -> Iterator[None]:
    """Inside the block the process's wisdom is ``saved`` alone (texts FFTW refuses leave it
    empty); after it, the process's wisdom is what it was before."""
    previous = pyfftw.export_wisdom()
    pyfftw.forget_wisdom()
    pyfftw.import_wisdom(saved)
    try:
        yield
    finally:
        pyfftw.forget_wisdom()
        pyfftw.import_wisdom(previous)
