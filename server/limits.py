"""What a job may ask of this server, checked before it is queued.

Every resource a scene can ask for is bounded here from the estimates that ``pipebed check``
shows (``engine.derived.Derived``): grid cells, steps, particles, memory, run time and the size of
the result store, each against a setting, and the store against the data directory's free space.
An excess names the scene key that drives it, the estimate and the limit.
"""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipebed.engine.derived import (
    BYTES_PER_CELL,
    BYTES_PER_MARKER,
    NS_PER_CELL_STEP,
    NS_PER_PARTICLE_SUBSTEP,
    Derived,
)
from pipebed.engine.scene import Scene
from pipebed.server.config import Settings
from pipebed.server.files import DiskReserve


@dataclass(frozen=True)
class Excess:
    loc: tuple[Any, ...]
    message: str


def _human(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if abs(n) < 1024.0 or unit == "PiB":
            return f"{n:.3g} {unit}"
        n /= 1024.0
    return f"{n:.3g} EiB"


def _resolution_key(scene: Scene) -> tuple[str, str]:
    return ("numerics", "dx" if scene.numerics.dx is not None else "cells_per_diameter")


def _end_key(scene: Scene) -> tuple[str, str]:
    run = scene.run
    key = "t_end" if run.t_end is not None else "t_star_end" if run.t_star_end else "steps"
    return ("run", key)


def exceeded(scene: Scene, d: Derived, settings: Settings) -> Iterator[Excess]:
    """Each limit of ``settings`` that the scene's estimates exceed, with the key to change."""
    if scene.numerics.device == "cuda" and settings.gpu_count == 0:
        yield Excess(("numerics", "device"),
                     "this server runs no GPU jobs: it has no CUDA device (PIPEBED_GPUS = 0, or "
                     "none found); submit with numerics.device = 'cpu' or to a server with a GPU")
    if d.n_cells > settings.max_cells:
        yield Excess(_resolution_key(scene),
                     f"the scene needs {d.n_cells} grid cells; this server runs at most "
                     f"{settings.max_cells} (PIPEBED_MAX_CELLS): coarsen or shrink the domain")
    if d.n_steps > settings.max_steps:
        yield Excess(_end_key(scene),
                     f"the scene needs about {d.n_steps} time steps; this server runs at most "
                     f"{settings.max_steps} (PIPEBED_MAX_STEPS): end the run earlier")
    if d.n_particles > settings.max_particles:
        yield Excess(("species",),
                     f"the scene holds {d.n_particles} particles; this server runs at most "
                     f"{settings.max_particles} (PIPEBED_MAX_PARTICLES)")
    if d.memory_bytes > settings.max_memory_bytes:
        markers = sum(d.markers[n] * (d.counts_random[n] + d.counts_placed[n]) for n in d.markers)
        key = (("numerics", "markers") if markers * BYTES_PER_MARKER > d.n_cells * BYTES_PER_CELL
               else _resolution_key(scene))
        yield Excess(key, f"the scene needs an estimated {_human(d.memory_bytes)} of memory; "
                     f"this server allows {_human(settings.max_memory_bytes)} a job "
                     "(PIPEBED_MAX_MEMORY_BYTES)")
    if d.estimated_wall_s > settings.max_wall_s:
        contacts = 3 * d.particle_substeps * d.n_particles * NS_PER_PARTICLE_SUBSTEP
        key = (("numerics", "particle_substeps") if contacts > d.n_cells * NS_PER_CELL_STEP
               else _end_key(scene))
        yield Excess(key, f"the scene needs an estimated {d.estimated_wall_s:.3g} s of run time; "
                     f"this server allows {settings.max_wall_s:.3g} s a job (PIPEBED_MAX_WALL_S)")
    if d.output_bytes > settings.max_output_bytes:
        key = ("run", "field_interval" if scene.run.field_interval else "output_interval")
        yield Excess(key, f"the scene would write an estimated {_human(d.output_bytes)} of "
                     f"results; this server allows {_human(settings.max_output_bytes)} a job "
                     "(PIPEBED_MAX_OUTPUT_BYTES)")


def disk_shortfall(d: Derived, settings: Settings) -> str | None:
    """Why the data directory (or the results directory, where the store goes) cannot take the
    job's store now (None when it can)."""
    root = _existing(settings.data_dir)
    if root == settings.data_dir and not DiskReserve(root).ensure():
        return (f"the data directory {settings.data_dir} is full: not even the "
                f"{_human(DiskReserve.SIZE)} kept to record failures fit")
    for name, folder in (("data", settings.data_dir), ("results", settings.results_dir)):
        if not isinstance(folder, Path):  # object storage: no free space to measure
            continue
        free = shutil.disk_usage(_existing(folder)).free - settings.disk_reserve_bytes
        if free <= 0:
            return (f"the {name} directory {folder} is full ({_human(max(free, 0))} free "
                    f"beyond the {_human(settings.disk_reserve_bytes)} kept in reserve)")
        if d.output_bytes > free:
            return (f"the scene would write an estimated {_human(d.output_bytes)}, more than "
                    f"the {_human(free)} free in {folder}")
    return None


def _existing(folder: Path) -> Path:
    """The folder, or its nearest ancestor that exists."""
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    return folder
