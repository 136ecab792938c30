"""One paper case, shortened, and its summary as JSON: for comparing two versions of the engine.

    .venv/bin/python benchmarks/case_summary.py scenes/case3.toml /tmp/new.zarr
    git worktree add /tmp/old <commit>
    PYTHONPATH=/tmp/old NUMBA_CACHE_DIR=/tmp/old/.cache/numba \\
        .venv/bin/python benchmarks/case_summary.py scenes/case3.toml /tmp/old.zarr

The engine is whichever ``pipebed`` comes first on the path (PYTHONPATH before the editable
install). Defaults: 8 cells per large diameter, 20 particle sub-steps, to t* = 5, averages from
t* = 2 (``--set`` adds overrides).
"""

from __future__ import annotations

import argparse
import json
import time

from pipebed.engine import Scene, run

DEFAULTS = ["numerics.cells_per_diameter=8", "numerics.particle_substeps=20",
            "run.t_star_end=5", "run.average_from_t_star=2"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scene")
    parser.add_argument("out")
    parser.add_argument("--set", action="append", default=[], help="key.path=value")
    args = parser.parse_args()
    scene = Scene.from_file(args.scene, DEFAULTS + args.set)
    start = time.monotonic()
    summary = run(scene, args.out, overwrite=True)
    summary["wall_s_here"] = time.monotonic() - start
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
