"""Sphere-wall bouncing in a viscous liquid against Gondret et al. (2002) / Joseph et al. (2001).

The experiments (``shared/reference/validation.md``, Collisions) give the effective restitution
e = |u_out / u_in| of a sphere hitting a wall in a liquid as a function of the Stokes number
St = rho_p u_in d / (9 mu): no rebound below St ~ 10, a monotonic rise above, and e close to the
dry value above St ~ 500; a common fit is e / e_dry = exp(-35 / St).

Method
------
Each case is ``scenes/bounce_st27.toml`` (a steel sphere, d = 6 mm, rho_p = 8083 kg/m3,
falling onto the bottom wall of a closed box of liquid) with a few keys overridden:

- ``numerics.cells_per_diameter`` = ``--cells`` (the scene asks for 12; default here 8);
- the *short box* (the main series): the box keeps the scene's width (6 d, so the same
  blockage) but is only ``--height`` diameters tall (6; the scene's is 12), and the sphere starts
  ``--gap`` diameters above the wall (3; the scene's 9.5) already moving down at the
  Schiller-Naumann terminal velocity of the scene (``Scene.derived().velocity_scale``, 0.523 m/s
  at the scene's viscosity), given as ``particles.0.velocity``, instead of from rest: half the
  cells and about a third of the steps. ``--scene-run`` adds a run of the scene file unchanged
  but for ``numerics.cells_per_diameter`` (``--scene-cells``; 12 is the file as it is);
- other Stokes numbers change only ``fluid.kinematic_viscosity`` (same sphere, same density
  ratio): u_in and St follow from the resolved approach.

The run records the sphere's centre height z and vertical velocity w every fluid step. With
h = z - R the gap to the wall (at z = 0) and eps = h / R:

- u_in: the approach speed -w at the moment eps first falls below eps_pw,dx = 0.075 (the start
  of the lubrication range, where the model of method.md section 6 takes over from the resolved
  flow), linearly interpolated between the two steps around the crossing;
- u_out: the upward velocity w when the sphere leaves that range again (interpolated at the
  crossing eps = 0.075; the largest w from there on, which is the same while drag and weight
  decelerate it), zero if it does not leave the range: e = u_out / u_in is the restitution of the
  whole modelled event, contact and lubrication, as the experiments see it from the trajectory.
  The peak w during the event (reached at the end of the contact, before the lubrication
  resists the separation) is reported too, as u_peak;
- e_dry = collisions.restitution_normal (0.97); St from u_in and the scene's rho_p, d, mu.

A run stops three steps of falling w after the sphere left the lubrication range (or when it
turns downwards), or, without rebound, ``--after`` contact durations N dt after entering it; the
St = 27 runs go on ``--follow`` seconds after the exit, for the trajectory plot.
The wall time of each run (set-up and stepping, one thread) is measured. Results go to a JSON
cache (``--cache``), so ``--report-only`` redraws the table and plots from finished runs.

Writes ``docs/validation_bounce.md`` (only the tables between its ``<!-- table:NAME -->``
markers; the discussion around them is kept), ``docs/img/bounce_restitution.png`` (e / e_dry
against St with the fit and the no-rebound region) and ``docs/img/bounce_st27_trajectory.png``
(gap / d against time for the St = 27 runs). ``--tag NAME --set KEY=VALUE`` makes a sensitivity
series, kept out of the main table and plot.

    NUMBA_NUM_THREADS=1 .venv/bin/python benchmarks/validate_bounce.py
    NUMBA_NUM_THREADS=1 .venv/bin/python benchmarks/validate_bounce.py --cells 8 12 --scene-run
    NUMBA_NUM_THREADS=1 .venv/bin/python benchmarks/validate_bounce.py --tag N16 --nu 1e-5 \\
        --set collisions.stretch_steps=16
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from pipebed.engine import Scene, Simulation  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SCENE = ROOT / "scenes" / "bounce_st27.toml"
EPS_PW_DX = 0.075
"""Outer edge of the particle-wall lubrication range, eps = h / R (method.md section 6)."""
FIT_ST = 35.0
"""e / e_dry = exp(-FIT_ST / St), the common fit of the experiments."""
NO_REBOUND_ST = 10.0
VISCOSITIES = (1.9e-4, 1.036e-4, 5.0e-5, 2.0e-5, 1.0e-5)
"""Kinematic viscosities (m2/s) of the cases: St about 12, 27, 73, 240, 560 at the scene's
terminal velocity; 1.036e-4 is the scene's own (St = 27)."""


@dataclass
class Result:
    """One bounce: the set-up, the trajectory and the measured restitution."""

    label: str
    overrides: list[str]
    nu: float
    cells: float
    grid: list[int]
    dx: float
    dt: float
    contact_time: float
    wall_s: float
    steps: int
    t: list[float] = field(repr=False)
    z: list[float] = field(repr=False)
    w: list[float] = field(repr=False)
    fh: list[float] = field(default_factory=list, repr=False)
    """Vertical hydrodynamic force on the sphere, each step (N)."""
    radius: float = 0.0
    rho_p: float = 0.0
    mu: float = 0.0
    e_dry: float = 0.97
    u_start: float = 0.0
    u_approach_max: float = 0.0
    u_in: float = math.nan
    t_in: float = math.nan
    u_out: float = 0.0
    t_out: float = math.nan
    u_peak: float = 0.0
    fluid_impulse: float = math.nan
    """Vertical hydrodynamic impulse on the sphere from t_in to t_out over m u_in."""
    min_gap: float = math.nan
    contact_duration: float = 0.0
    box: str = "short"
    group: str = ""
    follow: float = 0.0
    """Empty for the main series; a tag (``--tag``) for a sensitivity run."""

    @property
    def e(self) -> float:
        return self.u_out / self.u_in if self.u_in > 0.0 else math.nan

    @property
    def stokes(self) -> float:
        return self.rho_p * self.u_in * 2.0 * self.radius / (9.0 * self.mu)

    @property
    def fit(self) -> float:
        return math.exp(-FIT_ST / self.stokes) if self.stokes > 0.0 else 0.0


def scene_path(path: Path | None) -> Path:
    return SCENE if path is None else path


def case_overrides(path: Path, nu: float, cells: float, box: str, height: float, gap: float,
                   extra: list[str]) -> list[str]:
    """The overrides of the scene for one case (see the module docstring)."""
    base = Scene.from_file(path)
    d = base.species[0].diameter
    out = [f"fluid.kinematic_viscosity={nu!r}", f"numerics.cells_per_diameter={cells!r}"]
    if box == "short":
        wx, wy, _ = base.domain.size
        x0, y0, _ = base.particles[0].position
        out.append(f"domain.size=[{wx!r}, {wy!r}, {height * d!r}]")
        out.append(f"particles.0.position=[{x0!r}, {y0!r}, {(gap + 0.5) * d!r}]")
        probe = Scene.from_file(path, overrides=out + extra)
        u_t = probe.derived().velocity_scale
        out.append(f"particles.0.velocity=[0.0, 0.0, {-u_t!r}]")
    return out + list(extra)


def run_case(path: Path, label: str, overrides: list[str], after: float, t_max: float,
             box: str, follow: float = 0.0) -> Result:
    """Runs one bounce and measures u_in, u_out (module docstring); ``follow`` > 0 keeps
    stepping that long (s) after the sphere left the lubrication range (for the trajectory)."""
    start = time.perf_counter()
    scene = Scene.from_file(path, overrides=overrides)
    sim = Simulation(scene)
    d = scene.derived()
    p = sim.particles
    radius = float(p.radius[0])
    col = scene.collisions
    tc = col.stretch_steps * d.dt
    entry = EPS_PW_DX * radius
    t, z, w = [sim.t], [float(p.position[0, 2])], [float(p.velocity[0, 2])]
    fh: list[float] = [0.0]
    model = sim.particle_model
    t_entry: float | None = None
    t_exit: float | None = None
    while sim.proceed() and sim.t < t_max:
        sim.step()
        t.append(sim.t)
        z.append(float(p.position[0, 2]))
        w.append(float(p.velocity[0, 2]))
        fh.append(float(model.hydrodynamic_force[0, 2]))
        gap = z[-1] - radius
        if t_entry is None:
            if gap < entry:
                t_entry = sim.t
            continue
        if t_exit is None:
            if gap >= entry and w[-1] > 0.0:
                t_exit = sim.t
            elif sim.t - t_entry > after * tc:
                break
            continue
        if follow > 0.0:
            if sim.t - t_exit > follow:
                break
        elif w[-1] < w[-2] < w[-3] or w[-1] <= 0.0:
            break
    wall = time.perf_counter() - start
    res = Result(label=label, overrides=overrides, nu=scene.fluid.kinematic_viscosity,
                 follow=follow,
                 cells=float(d.cells_per_diameter), grid=list(d.grid), dx=d.dx, dt=d.dt,
                 contact_time=tc, wall_s=wall, steps=sim.step_count, t=t, z=z, w=w, fh=fh,
                 radius=radius, rho_p=float(p.density[0]), mu=scene.fluid.dynamic_viscosity,
                 e_dry=col.restitution_normal, u_start=-w[0], box=box)
    measure(res)
    return res


def measure(res: Result) -> None:
    """u_in at the entry into the lubrication range, u_out the peak rebound after it."""
    t, z, w = np.array(res.t), np.array(res.z), np.array(res.w)
    gap = z - res.radius
    entry = EPS_PW_DX * res.radius
    below = np.nonzero(gap < entry)[0]
    res.min_gap = float(gap.min())
    contact = gap < 0.0
    res.contact_duration = float(np.sum(np.diff(t)[contact[1:]]))
    if below.size == 0 or below[0] == 0:
        return
    i = int(below[0])
    s = (gap[i - 1] - entry) / (gap[i - 1] - gap[i])
    res.u_in = float(-(w[i - 1] + s * (w[i] - w[i - 1])))
    res.t_in = float(t[i - 1] + s * (t[i] - t[i - 1]))
    res.u_approach_max = float(-w[:i].min())
    res.u_peak = max(0.0, float(w[i:].max()))
    out = np.nonzero((gap[i:] >= entry) & (w[i:] > 0.0))[0]
    if out.size == 0:
        return
    j = i + int(out[0])
    s = (entry - gap[j - 1]) / (gap[j] - gap[j - 1])
    res.t_out = float(t[j - 1] + s * (t[j] - t[j - 1]))
    res.u_out = max(float(w[j - 1] + s * (w[j] - w[j - 1])), float(w[j:].max()))
    if len(res.fh) == len(t):
        mass = res.rho_p * 4.0 / 3.0 * math.pi * res.radius**3
        lo = np.clip(t[:-1], res.t_in, res.t_out)
        hi = np.clip(t[1:], res.t_in, res.t_out)
        res.fluid_impulse = float(np.sum(np.array(res.fh[1:]) * (hi - lo)) / (mass * res.u_in))


def _is_scene_viscosity(path: Path, overrides: list[str]) -> bool:
    """True for the St = 27 case itself (the scene's own viscosity)."""
    nu = Scene.from_file(path).fluid.kinematic_viscosity
    return Scene.from_file(path, overrides=overrides).fluid.kinematic_viscosity == nu


def load_cache(cache: Path) -> dict[str, Result]:
    if not cache.exists():
        return {}
    raw = json.loads(cache.read_text())
    out = {}
    for k, v in raw.items():
        out[k] = Result(**v)
        measure(out[k])
    return out


def save_cache(cache: Path, result: Result) -> None:
    """Adds one run to the cache file (re-read first, so that concurrent runs keep theirs)."""
    cache.parent.mkdir(parents=True, exist_ok=True)
    raw = json.loads(cache.read_text()) if cache.exists() else {}
    raw[result.label] = asdict(result)
    tmp = cache.with_suffix(".tmp")
    tmp.write_text(json.dumps(raw))
    tmp.replace(cache)


def write_table(results: list[Result]) -> str:
    """The markdown table of the runs (St, e, e / e_dry, the fit, resolution, wall time)."""
    lines = [
        "| case | box | St | u_in (m/s) | u_out (m/s) | e measured | e / e_dry | exp(-35/St) "
        "| u_peak / u_in | max overlap / R | cells per d | grid | dt (s) "
        "| N dt (s) | steps | wall s |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- "
        "| ---: "
        "| ---: | ---: | ---: |",
    ]
    for r in sorted(results, key=lambda r: (r.box, r.cells, r.stokes)):
        lines.append(
            f"| {r.label} | {r.box} | {r.stokes:.1f} | {r.u_in:.4f} | {r.u_out:.4f} | "
            f"{r.e:.3f} | {r.e / r.e_dry:.3f} | {r.fit:.3f} | {r.u_peak / r.u_in:.3f} | "
            f"{max(0.0, -r.min_gap) / r.radius:.3f} | {r.cells:g} | "
            f"{'x'.join(map(str, r.grid))} | {r.dt:.2e} | {r.contact_time:.2e} | {r.steps} | "
            f"{r.wall_s:.0f} |")
    return "\n".join(lines)


def plot_restitution(results: list[Result], png: Path) -> None:
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    st = np.geomspace(3.0, 2000.0, 300)
    ax.axvspan(st[0], NO_REBOUND_ST, color="0.88", label="no rebound (St < ~10)")
    ax.plot(st, np.exp(-FIT_ST / st), "k-", label="experiments: exp(-35 / St)")
    markers = {"short": "o", "scene": "s"}
    for box in ("short", "scene"):
        for cells in sorted({r.cells for r in results if r.box == box}):
            sel = sorted((r for r in results if r.box == box and r.cells == cells),
                         key=lambda r: r.stokes)
            if sel:
                ax.plot([r.stokes for r in sel], [r.e / r.e_dry for r in sel],
                        markers[box] + ("--" if box == "short" else ""), ms=7,
                        label=f"pipebed, {box} box, {cells:g} cells per d")
    ax.set_xscale("log")
    ax.set_xlim(st[0], st[-1])
    ax.set_ylim(-0.02, 1.05)
    ax.set_xlabel("St = rho_p u_in d / (9 mu)")
    ax.set_ylabel("e / e_dry")
    ax.set_title("Sphere-wall bounce in a liquid (Gondret et al. 2002)")
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=120)
    plt.close(fig)


def plot_trajectory(results: list[Result], png: Path) -> None:
    """gap / d against time from the release, and gap / d, w / u_in about the impact."""
    fig, (a0, a1, a2) = plt.subplots(3, 1, figsize=(6.4, 8.4))
    for r in sorted(results, key=lambda r: (r.box, r.cells)):
        if not math.isfinite(r.t_in):
            continue
        t = np.array(r.t)
        gap = (np.array(r.z) - r.radius) / (2.0 * r.radius)
        label = f"{r.box} box, {r.cells:g} cells per d (St = {r.stokes:.1f}, e = {r.e:.2f})"
        line = a0.plot(t * 1e3, gap, "-", label=label)[0]
        ts = (t - r.t_in) * 1e3
        a1.plot(ts, gap, ".-", ms=3, color=line.get_color(), label=label)
        a2.plot(ts, np.array(r.w) / r.u_in, ".-", ms=3, color=line.get_color())
    a0.axhline(0.0, color="k", lw=0.8)
    a0.set_xlabel("t (ms) from the release")
    a0.set_ylabel("gap / d")
    a0.legend(fontsize=7)
    a0.set_title("St = 27 case (bounce_st27): gap over d against time")
    for ax in (a1, a2):
        ax.axvline(0.0, color="0.6", lw=0.8, ls=":")
        ax.axhline(0.0, color="k", lw=0.8)
        ax.set_xlim(-6.0, 10.0)
    a1.axhline(EPS_PW_DX / 2.0, color="0.5", lw=0.8, ls="--")
    a1.text(0.01, EPS_PW_DX / 2.0, " lubrication range h < 0.075 R", fontsize=7,
            transform=a1.get_yaxis_transform(), va="bottom")
    a1.set_ylim(-0.08, 0.3)
    a1.set_ylabel("gap / d (about the impact)")
    a2.set_ylabel("w / u_in")
    a2.set_xlabel("t - t_in (ms), t_in: entry into the lubrication range")
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=120)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", type=Path, default=None, help="the St = 27 scene file")
    parser.add_argument("--cells", type=float, nargs="+", default=[8.0],
                        help="cells per diameter (one run of every case per value)")
    parser.add_argument("--nu", type=float, nargs="+", default=list(VISCOSITIES),
                        help="kinematic viscosities of the cases (m2/s)")
    parser.add_argument("--height", type=float, default=6.0, help="short box height / d")
    parser.add_argument("--gap", type=float, default=3.0,
                        help="short box: initial gap to the wall / d")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="further scene overrides for every case of this call")
    parser.add_argument("--scene-run", action="store_true",
                        help="also run the scene file unchanged (but for the resolution)")
    parser.add_argument("--scene-cells", type=float, default=None,
                        help="resolution of the --scene-run (default: the first --cells)")
    parser.add_argument("--no-short", action="store_true", help="skip the short-box cases")
    parser.add_argument("--after", type=float, default=12.0,
                        help="without rebound, stop this many N dt after the entry")
    parser.add_argument("--follow", type=float, default=0.03,
                        help="St = 27 runs: time (s) followed after the rebound, for the plot")
    parser.add_argument("--t-max", type=float, default=1.0, help="cap on simulated time (s)")
    parser.add_argument("--cache", type=Path, default=ROOT / "runs/validate_bounce.json")
    parser.add_argument("--rerun", action="store_true", help="ignore finished runs in the cache")
    parser.add_argument("--report-only", action="store_true")
    parser.add_argument("--tag", default="",
                        help="name of a sensitivity series (kept out of the main table/plot)")
    parser.add_argument("--md", type=Path, default=ROOT / "docs/validation_bounce.md")
    parser.add_argument("--png", type=Path, default=ROOT / "docs/img/bounce_restitution.png")
    parser.add_argument("--trajectory-png", type=Path,
                        default=ROOT / "docs/img/bounce_st27_trajectory.png")
    args = parser.parse_args()
    path = scene_path(args.scene)
    results = load_cache(args.cache)
    tag = f"{args.tag}_" if args.tag else ""
    todo: list[tuple[str, list[str], str]] = []
    if not args.no_short:
        for cells in args.cells:
            for nu in args.nu:
                ov = case_overrides(path, nu, cells, "short", args.height, args.gap, args.set)
                todo.append((f"{tag}short_nu{nu:.3g}_c{cells:g}", ov, "short"))
    if args.scene_run:
        cells = args.scene_cells or args.cells[0]
        ov = [f"numerics.cells_per_diameter={cells!r}"] + args.set
        todo.append((f"{tag}scene_c{cells:g}", ov, "scene"))
    if not args.report_only:
        for key, ov, box in todo:
            follow = args.follow if _is_scene_viscosity(path, ov) else 0.0
            old = results.get(key)
            if (old is not None and not args.rerun and old.overrides == ov
                    and old.follow >= follow):
                continue
            r = run_case(path, key, ov, args.after, args.t_max, box, follow)
            r.group = args.tag
            results[key] = r
            save_cache(args.cache, r)
            print(f"{key}: St = {r.stokes:.1f}, u_in = {r.u_in:.4f}, u_out = {r.u_out:.4f}, "
                  f"e = {r.e:.3f}, e/e_dry = {r.e / r.e_dry:.3f}, fit {r.fit:.3f}, "
                  f"{r.steps} steps, {r.wall_s:.0f} s", flush=True)
    done = [r for r in results.values() if math.isfinite(r.u_in)]
    main_series = [r for r in done if not r.group]
    others = [r for r in done if r.group]
    tables = {"main": write_table(main_series), "sensitivity": write_table(others)}
    for name, table in tables.items():
        print(f"{name}:\n{table}")
    plot_restitution(main_series, args.png)
    plot_trajectory([r for r in main_series if abs(r.nu - 1.036e-4) < 1e-9],
                    args.trajectory_png)
    write_doc(args.md, tables)


def write_doc(md: Path, tables: dict[str, str], stub: str | None = None) -> None:
    """Puts each table between its markers ``<!-- table:NAME -->`` and ``<!-- /table:NAME -->``
    of the page (the hand-written discussion around them is kept); a missing page starts from
    ``stub`` (this page's by default)."""
    md.parent.mkdir(parents=True, exist_ok=True)
    text = md.read_text() if md.exists() else (DOC_STUB if stub is None else stub)
    for name, table in tables.items():
        begin, end = f"<!-- table:{name} -->", f"<!-- /table:{name} -->"
        if begin not in text:
            text += f"\n{begin}\n{end}\n"
        head, rest = text.split(begin, 1)
        _, tail = rest.split(end, 1)
        text = f"{head}{begin}\n{table}\n{end}{tail}"
    md.write_text(text)


DOC_STUB = """# Validation: sphere-wall bouncing in a viscous liquid

Generated by `NUMBA_NUM_THREADS=1 .venv/bin/python benchmarks/validate_bounce.py` (the method is
in the script's docstring).

## Main series

<!-- table:main -->
<!-- /table:main -->

## Sensitivity runs

<!-- table:sensitivity -->
<!-- /table:sensitivity -->
"""


if __name__ == "__main__":
    main()
