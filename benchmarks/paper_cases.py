"""The paper's pipe cases at a resolution this machine affords; writes docs/paper_cases.md.

    .venv/bin/python benchmarks/paper_cases.py [--cells 6] [--t-star 50] [--average-from 20]
        [--dt-factor 1.0] [--out runs/]

Runs scenes/case1.toml, case2.toml and case3.toml (resolution, end time and start of the
averaging window overridden), plots each store (``pipebed plot``) and checks the paper's findings
(method.md section 8): a bed forms in every case; at theta = 0.04 (case 2) the particles move
faster than at theta = 0.02 (case 1); with small particles added (case 3) the large particles
move faster than in case 1 and sit higher.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import xarray as xr
import zarr

from pipebed.engine import Scene, run
from pipebed.engine.plots import plot_store
from pipebed.engine.store import has_checkpoint, read_attrs

ROOT = Path(__file__).resolve().parents[1]
SCENES = ROOT / "scenes"


def averaged(store: Path, average_from: float, u_b: float, d: float) -> dict[str, float]:
    root = xr.open_zarr(store, consolidated=False)
    series = xr.open_zarr(store, group="series", consolidated=False)
    particles = xr.open_zarr(store, group="particles", consolidated=False)
    t_star = root["time"].values * u_b / d
    window = t_star >= average_from
    out = {"frames": int(window.sum())}
    for name in series.data_vars:
        out[name] = float(np.nanmean(series[name].values[window]))
    pos = particles["position"].values[window]
    species = particles["species"].values
    for s in np.unique(species):
        out[f"mean_height_{int(s)}"] = float(pos[:, species == s, 2].mean())
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--cells", type=float, default=8.0)
    ap.add_argument("--t-star", type=float, default=50.0)
    ap.add_argument("--average-from", type=float, default=20.0)
    ap.add_argument("--dt-factor", type=float, default=1.0,
                    help="multiply the paper's dt (the coarse grid allows a larger one)")
    ap.add_argument("--substeps", type=int, default=50, help="particle sub-steps per stage")
    ap.add_argument("--out", type=Path, default=ROOT / "runs")
    ap.add_argument("--cases", default="case1,case2,case3",
                    help="the cases to run now (the others are read from their stores)")
    ap.add_argument("--resume", action="store_true",
                    help="continue the cases to run from their stores' checkpoints")
    ap.add_argument("--partial", action="store_true",
                    help="also report stores still running (averages up to their last frame)")
    args = ap.parse_args()
    to_run = set(args.cases.split(",")) if args.cases else set()
    args.out.mkdir(parents=True, exist_ok=True)
    img = ROOT / "docs" / "img"
    img.mkdir(parents=True, exist_ok=True)
    results, walls, scenes = {}, {}, {}
    for case in ("case1", "case2", "case3"):
        scene = Scene.from_file(SCENES / f"{case}.toml", [
            f"numerics.cells_per_diameter={args.cells}", f"run.t_star_end={args.t_star}",
            f"run.average_from_t_star={args.average_from}",
            f"numerics.dt={8.154e-5 * args.dt_factor}",
            f"numerics.particle_substeps={args.substeps}"])
        scenes[case] = scene
        store = args.out / f"{case}.zarr"
        if case in to_run:
            resume = args.resume and has_checkpoint(store)
            run(scene, store, resume=resume, overwrite=not resume)
        if not store.exists():
            print(f"{case}: no store at {store}; skipped")
            continue
        if case in to_run or args.cases == "":
            plot_store(store, img)
        attrs = read_attrs(zarr.open_group(str(store), mode="r"))
        status = attrs.get("status")
        if status != "finished" and not (args.partial and status == "running"):
            print(f"{case}: {store} is not finished ({status}); skipped")
            continue
        summary = attrs.get("summary", {})
        reached = float(zarr.open_group(str(store), mode="r")["time"][-1])
        walls[case] = summary.get("wall_s", float("nan"))
        results[case] = averaged(store, args.average_from, scene.flow.bulk_velocity,
                                 scene.domain.diameter)
        results[case]["summary"] = summary
        results[case]["t_star_reached"] = reached * scene.flow.bulk_velocity / scene.domain.diameter
        results[case]["status"] = status
        print(case, json.dumps(results[case], default=str))

    if len(results) < 3:
        return
    c1, c2, c3 = results["case1"], results["case2"], results["case3"]
    u1, u2, u3 = (c["mean_velocity_large"] for c in (c1, c2, c3))
    ub1, ub2 = scenes["case1"].flow.bulk_velocity, scenes["case2"].flow.bulk_velocity
    checks = [
        ("a bed forms in every case (bed height > one large diameter)",
         all(c["bed_height"] > 1e-3 for c in results.values()),
         ", ".join(f"{k}: {v['bed_height'] * 1e3:.2f} mm" for k, v in results.items())),
        ("theta = 0.04 moves the particles faster than theta = 0.02 (u_p / U_b)",
         u2 / ub2 > u1 / ub1, f"case 2: {u2 / ub2:.3f}, case 1: {u1 / ub1:.3f}"),
        ("small particles added make the large ones move faster (case 3 vs case 1)",
         u3 > u1, f"case 3: {u3 / ub1:.3f}, case 1: {u1 / ub1:.3f} (u_p / U_b)"),
        ("small particles lift the large ones (mean height of the large spheres)",
         c3["mean_height_0"] > c1["mean_height_0"],
         f"case 3: {c3['mean_height_0'] * 1e3:.3f} mm, case 1: {c1['mean_height_0'] * 1e3:.3f} mm"),
    ]
    lines = ["# The paper's pipe cases", "",
             f"Command: `.venv/bin/python benchmarks/paper_cases.py --cells {args.cells:g} "
             f"--t-star {args.t_star:g} --average-from {args.average_from:g} "
             f"--dt-factor {args.dt_factor:g} --substeps {args.substeps}` on the 2-core "
             "development machine (one process per case, `--cases caseN`, then `--cases ''` "
             "to assemble this page from the stores).", "",
             f"{args.cells:g} cells per large diameter (the paper: 16-20), t* up to "
             f"{args.t_star:g} (the paper: 300), averages over t* >= {args.average_from:g} "
             "(the paper: 200 D/U_b after development). Shields numbers tau_w / ((rho_p - rho_f) "
             "g d) with the laminar tau_w = 8 mu U_b / D.", "",
             "| case | theta | t* reached | wall time (s) | mean u_p / U_b (large) "
             "| mean u_p / U_b (small) | bed height (mm) | -dp/dx (Pa/m) | -dp/dx / laminar |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for case, c in results.items():
        sc = scenes[case]
        u_b = sc.flow.bulk_velocity
        lam = 32.0 * sc.fluid.dynamic_viscosity * u_b / sc.domain.diameter**2
        theta = ", ".join(f"{v:.3f}" for v in sc.derived().shields.values())
        small = c.get("mean_velocity_small")
        lines.append(
            f"| {case} | {theta} | {c['t_star_reached']:.1f} ({c['status']}) | {walls[case]:.0f} "
            f"| {c['mean_velocity_large'] / u_b:.3f} | "
            f"{'' if small is None else f'{small / u_b:.3f}'} | {c['bed_height'] * 1e3:.2f} | "
            f"{-c['pressure_gradient']:.1f} | {-c['pressure_gradient'] / lam:.2f} |")
    lines += ["", "## The paper's findings", "", "| finding | holds | measured |",
              "| --- | --- | --- |"]
    lines += [f"| {name} | {'yes' if ok else '**no**'} | {detail} |" for name, ok, detail in checks]
    lines += ["", "## Figures", ""]
    for case in results:
        lines += [f"### {case}", "", f"![{case} maps](img/{case}_maps.png)", "",
                  f"![{case} velocity](img/{case}_velocity.png)", "",
                  f"![{case} snapshot](img/{case}_snapshot.png)", ""]
    (ROOT / "docs" / "paper_cases.md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
