"""Print a small run's store as xarray sees it: ``print(xr.open_datatree(store, engine="zarr"))``.

The output is the layout shown in docs/conventions.md (a triply periodic box with two settling
spheres, 20 steps, a frame every 4 steps and two fluid snapshots):

    PYTHONPATH=$PWD .venv/bin/python benchmarks/store_layout.py [STORE]
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import xarray as xr

from pipebed.engine import Scene, run
from pipebed.engine.reference import two_grains

SCENE = two_grains("layout", numerics={"dt": 5e-4},
                  run={"steps": 20, "output_interval": 2e-3, "field_interval": 5e-3})


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        store = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(tmp) / "layout.zarr"
        run(Scene.model_validate(SCENE), store, overwrite=True)
        with xr.set_options(display_width=100):
            print(xr.open_datatree(store, engine="zarr"))


if __name__ == "__main__":
    main()
