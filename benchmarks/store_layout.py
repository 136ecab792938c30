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

SCENE = {
    "name": "layout",
    "fluid": {"density": 1000.0, "kinematic_viscosity": 1.0e-6},
    "domain": {"kind": "periodic", "size": [1.5e-3, 1.5e-3, 1.5e-3]},
    "flow": {"bulk_velocity": 0.01},
    "species": [{"name": "grain", "diameter": 5.0e-4, "density": 2500.0}],
    "particles": [
        {"species": "grain", "position": [2.5e-4, 5.0e-4, 5.0e-4]},
        {"species": "grain", "position": [7.5e-4, 5.0e-4, 4.0e-4]},
    ],
    "numerics": {"dx": 1.25e-4, "dt": 5e-4, "particle_substeps": 5},
    "run": {"steps": 20, "output_interval": 2e-3, "field_interval": 5e-3},
}


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        store = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(tmp) / "layout.zarr"
        run(Scene.model_validate(SCENE), store, overwrite=True)
        with xr.set_options(display_width=100):
            print(xr.open_datatree(store, engine="zarr"))


if __name__ == "__main__":
    main()
