"""The command line: ``pipebed check | run | compile | plot | serve | view``.

It sits above the three parts (the engine, the server, the viewer) and imports each only when its
command runs, so that the engine never imports the server.

The contract of ``check``, ``run``, ``plot``, ``serve`` and ``view`` is the project's interface
statement (section 3); ``compile`` fills the kernel cache ahead of the first run.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

from pydantic import ValidationError

from pipebed import __version__
from pipebed.engine.scene import Scene, format_errors


def _load(path: str, sets: list[str]) -> Scene:
    try:
        return Scene.from_file(path, sets)
    except ValidationError as exc:
        print(f"{path}: invalid scene", file=sys.stderr)
        for line in format_errors(exc):
            print(f"  {line}", file=sys.stderr)
        raise SystemExit(2) from None
    except (OSError, ValueError) as exc:
        print(f"{path}: {exc}", file=sys.stderr)
        raise SystemExit(2) from None


def _human_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024:
            return f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} TiB"


def check(args: argparse.Namespace) -> int:
    scene = _load(args.scene, args.set)
    d = scene.derived()
    rows = [
        ("scene", scene.name),
        ("fidelity", d.fidelity),
        ("precision", d.precision),
        ("grid", " x ".join(map(str, d.grid)) + f" = {d.n_cells:,} cells"),
        ("dx", f"{d.dx:.4e} m" + (f" ({d.cells_per_diameter:.2f} cells per largest diameter)"
                                 if d.cells_per_diameter else "")),
        ("domain", " x ".join(f"{x:.4e}" for x in d.lengths) + " m"),
        ("dt", f"{d.dt:.4e} s ({d.dt_mode}); stability limits: advective "
               f"{d.dt_advective_limit:.3e} s, viscous {d.dt_viscous_limit:.3e} s"
               + (f"; contact overlap {d.dt_contact_limit:.3e} s"
                  if math.isfinite(d.dt_contact_limit) else "")),
        ("CFL", f"{d.cfl:.3f} (velocity scale {d.velocity_scale:.4g} m/s)"),
        ("viscous number", f"{d.viscous_number:.4f}  (nu dt / dx^2)"),
        ("Re_b", f"{d.reynolds_bulk:.2f}" if d.reynolds_bulk is not None else "no flow"),
    ]
    for name, theta in d.shields.items():
        rows.append((f"Shields ({name})", f"{theta:.4f}  (tau_w = 8 mu U_b / D)"))
    for name in d.counts_random:
        rows.append((f"particles ({name})", f"{d.counts_random[name]} random + "
                     f"{d.counts_placed[name]} placed, {d.markers[name]} markers each"))
    rows += [
        ("sub-steps", str(d.particle_substeps)),
        ("models", ", ".join(d.models)),
        ("steps", f"{d.n_steps:,} to t = {d.t_end:.4e} s"
                  + (" (at the largest dt; more where the flow is faster)"
                     if scene.numerics.dt is None else "")),
        ("memory", _human_bytes(d.memory_bytes)),
        ("estimated wall time", f"{d.estimated_wall_s:,.0f} s on the 2-core reference machine"),
    ]
    if args.json:
        print(json.dumps(d.as_dict(), indent=2, default=str))
    else:
        width = max(len(k) for k, _ in rows)
        for k, v in rows:
            print(f"{k:<{width}}  {v}")
    return 0


BAR_FORMAT = "{desc}: {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} [{elapsed}{postfix}]"
"""tqdm's own rate and ETA would count the compilation: the ETA shown is the engine's."""


def _clock(seconds: float) -> str:
    minutes, s = divmod(int(round(seconds)), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}:{minutes:02d}:{s:02d}" if hours else f"{minutes:02d}:{s:02d}"


def run_command(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from pipebed.engine.run import COMPILING, Progress, run
    from pipebed.engine.simulation import SimulationError
    from pipebed.engine.store import StoreExists

    scene = _load(args.scene, args.set)
    d = scene.derived()
    bar = tqdm(total=d.n_steps, unit="step", dynamic_ncols=True, disable=args.quiet,
               bar_format=BAR_FORMAT, desc="starting")

    def progress(p: Progress) -> None:
        bar.total, bar.n = p.n_steps, p.step
        if p.phase == COMPILING:
            bar.set_description_str("compiling", refresh=False)
            bar.set_postfix_str("building the simulation and compiling the kernels (cached "
                                "after the first run; `pipebed compile` does it ahead)",
                                refresh=False)
        else:
            eta = "?" if p.eta_s is None else _clock(p.eta_s)
            bar.set_description_str("running", refresh=False)
            bar.set_postfix_str(f"ETA {eta}, t*={p.t_star:.2f} t={p.t:.3e}s", refresh=False)
        bar.refresh()

    try:
        summary = run(scene, args.out, resume=args.resume, overwrite=args.overwrite,
                      progress=progress)
    except (StoreExists, FileNotFoundError, ValueError) as exc:
        bar.close()
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except SimulationError as exc:
        bar.close()
        print(f"error: {exc}; the store keeps the frames and the last checkpoint",
              file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        bar.close()
        print(f"interrupted: {args.out} holds a checkpoint; continue with --resume",
              file=sys.stderr)
        return 130
    bar.close()
    print(json.dumps(summary, indent=2, default=str))
    return 0


def compile_command(args: argparse.Namespace) -> int:
    from pipebed.engine import CACHE_DIR
    from pipebed.engine.warmup import PRECISIONS, WARMUP_SCENES, compile_kernels

    jobs = args.jobs or min(len(PRECISIONS), os.cpu_count() or 1)
    print(f"compiling the engine's kernels into {CACHE_DIR} ({len(WARMUP_SCENES)} tiny scenes "
          f"in {' and '.join(PRECISIONS)}, {jobs} at once; minutes the first time, seconds "
          "once cached)", flush=True)

    def report(name: str, seconds: float) -> None:
        print(f"  {name:<32} {seconds:7.1f} s", flush=True)

    start = time.perf_counter()
    compile_kernels(report, jobs=jobs)
    print(f"done in {time.perf_counter() - start:.1f} s")
    return 0


def plot_command(args: argparse.Namespace) -> int:
    from pipebed.engine.plots import plot_store

    for path in plot_store(Path(args.store), Path(args.out) if args.out else None):
        print(path)
    return 0


def serve_command(args: argparse.Namespace) -> int:
    from pipebed.server.app import serve

    data_dir = args.data_dir or os.environ.get("PIPEBED_DATA_DIR") or "data"
    serve(host=args.host, port=args.port, data_dir=data_dir, workers=args.workers,
          dask=args.dask, token=args.token)
    return 0


def view_command(args: argparse.Namespace) -> int:
    from pipebed.viewer import serve_store

    serve_store(args.store, host=args.host, port=args.port, token=args.token)
    return 0


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="pipebed", description=__doc__)
    p.add_argument("--version", action="version", version=f"pipebed {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    def with_scene(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("scene", help="scene document (TOML or JSON)")
        sp.add_argument("--set", action="append", default=[], metavar="KEY.PATH=VALUE",
                        help="override a scene key (value parsed as TOML)")

    sp = sub.add_parser("check", help="validate a scene and print the derived numbers")
    with_scene(sp)
    sp.add_argument("--json", action="store_true", help="print the derived numbers as JSON")
    sp.set_defaults(func=check)

    sp = sub.add_parser("run", help="run a scene into a zarr store")
    with_scene(sp)
    sp.add_argument("--out", required=True, help="the result store: a directory STORE.zarr, or "
                    "an fsspec URL such as s3://bucket/STORE.zarr")
    mode = sp.add_mutually_exclusive_group()
    mode.add_argument("--resume", action="store_true",
                      help="continue from the store's checkpoint; with --set run.t_end, "
                      "run.t_star_end or run.steps a finished run continues to a later end")
    mode.add_argument("--overwrite", action="store_true", help="replace an existing store")
    sp.add_argument("--quiet", action="store_true", help="no progress bar")
    sp.set_defaults(func=run_command)

    sp = sub.add_parser("compile", aliases=["warmup"],
                        help="compile the kernels into the cache ahead of the first run")
    sp.add_argument("--jobs", type=int, default=0,
                    help="processes compiling at once (default: one per precision, at most one "
                         "per core)")
    sp.set_defaults(func=compile_command)

    sp = sub.add_parser("plot", help="write PNGs of the paper's figure types from a store")
    sp.add_argument("store")
    sp.add_argument("--out", help="directory for the PNGs (default: next to the store)")
    sp.set_defaults(func=plot_command)

    sp = sub.add_parser("serve", help="the job server with its workers and the 3D viewer",
                        description="Options left out come from the environment (PIPEBED_HOST, "
                        "PIPEBED_PORT, ..., PIPEBED_THREADS_PER_WORKER: server/config.py).")
    sp.add_argument("--host", default=None, help="default PIPEBED_HOST or 127.0.0.1")
    sp.add_argument("--port", type=int, default=None, help="default PIPEBED_PORT or 8000")
    sp.add_argument("--data-dir", default=None, help="default PIPEBED_DATA_DIR or ./data")
    sp.add_argument("--workers", type=int, default=None,
                    help="jobs at once; default PIPEBED_WORKERS or 1")
    sp.add_argument("--dask", default=None, metavar="ADDRESS",
                    help="run jobs on a Dask distributed scheduler (PIPEBED_DASK)")
    sp.add_argument("--token", default=None,
                    help="require this bearer token (PIPEBED_TOKEN)")
    sp.set_defaults(func=serve_command)

    sp = sub.add_parser("view", help="open a store in the 3D viewer")
    sp.add_argument("store", help="a store path or a store URL of the server")
    sp.add_argument("--host", default="127.0.0.1")
    sp.add_argument("--port", type=int, default=8080)
    sp.add_argument("--token", default=None, help="bearer token of the server")
    sp.set_defaults(func=view_command)
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    raise SystemExit(main())
