"""Averages of the paper cases' stores over windows of t*: to compare runs whose windows differ.

    .venv/bin/python benchmarks/paper_windows.py runs/case1.zarr runs/case2.zarr runs/case3.zarr \\
        --window 10 25 --window 20 50

For each store and window a <= t* <= b (t* = t U_b / D): the mean particle velocity of each
species over U_b, the bed height, -dp/dx and the mean height of each species' centres, as a
markdown table. Reads the arrays with zarr alone (any version of the store's attributes).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import zarr


def window_means(store: Path, lo: float, hi: float) -> dict[str, float]:
    root = zarr.open_group(str(store), mode="r")
    scene = root.attrs["scene"]
    scene = json.loads(scene) if isinstance(scene, str) else scene
    u_b, d = scene["flow"]["bulk_velocity"], scene["domain"]["diameter"]
    t_star = root["time"][:] * u_b / d
    sel = (t_star >= lo) & (t_star <= hi)
    out: dict[str, float] = {"frames": int(sel.sum()), "t_star_last": float(t_star[-1])}
    series = root["series"]
    for name in series.array_keys():
        values = series[name][:][: len(t_star)]
        out[name] = float(np.nanmean(values[sel])) if sel.any() else float("nan")
    position = root["particles/position"]
    species = root["particles/species"][:]
    names = [s["name"] for s in scene["species"]]
    frames = np.flatnonzero(sel)
    for s, name in enumerate(names):
        z = [position[f][species == s, 2].mean() for f in frames]
        out[f"height_{name}"] = float(np.mean(z)) if z else float("nan")
    out["u_b"] = u_b
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("stores", nargs="+", type=Path)
    parser.add_argument("--window", nargs=2, type=float, action="append", required=True,
                        metavar=("FROM", "TO"))
    args = parser.parse_args()
    print("| case | t* window | frames | u_p / U_b large | u_p / U_b small | bed height (mm) "
          "| -dp/dx (Pa/m) | mean height large (mm) | mean height small (mm) |")
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for store in args.stores:
        for lo, hi in args.window:
            m = window_means(store, lo, hi)
            u_b = m["u_b"]
            small = m.get("mean_velocity_small")
            h_small = m.get("height_small")
            print(f"| {store.stem} | {lo:g}-{min(hi, m['t_star_last']):.4g} | {m['frames']} "
                  f"| {m['mean_velocity_large'] / u_b:.3f} "
                  f"| {'' if small is None else f'{small / u_b:.3f}'} "
                  f"| {m['bed_height'] * 1e3:.2f} | {-m['pressure_gradient']:.1f} "
                  f"| {m['height_large'] * 1e3:.3f} "
                  f"| {'' if h_small is None else f'{h_small * 1e3:.3f}'} |")


if __name__ == "__main__":
    main()
