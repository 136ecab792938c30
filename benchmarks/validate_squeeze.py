"""Resolved squeeze flow: where the grid stops resolving the gap, and the lubrication cut-offs.

A sphere of diameter d is driven at a constant low-Reynolds velocity U towards a plane wall, and
two equal spheres towards each other, with the real engine (``engine.reference.squeeze_approach``:
a ``Simulation`` of a scene whose sphere velocities are reset to the prescribed ones before every
step, no gravity). The resolved hydrodynamic force F_IBM(h) on the sphere is recorded against the
mid-step gap h at 8, 12 and 16 cells per diameter, and compared with the exact Stokes force:

- wall: Brenner (1961), F = 6 pi mu a U lambda_B(alpha), cosh alpha = (a + h) / a;
- pair (each sphere at U / 2 towards the other, relative velocity U): by symmetry the mid-plane
  is a flat free surface, Brenner's (1961) free-surface series, F = 6 pi mu a (U / 2) lambda_F,
  cosh alpha = (a + h / 2) / a; it tends to Jeffrey & Onishi's 6 pi mu a U / (4 xi), xi = h / a.

The engine's correction (17) with (19) or (18') is added with the cut-off h_dx = c dx; for each
run the c that keeps (F_IBM + correction) / F_ref closest to 1 over the gaps from eps_sigma a to
one diameter (or from 0.3 d below the start, for runs started closer) is found (``cutoff``), and
c = c_8 (N / 8)^q is fitted to those (``power_fit``); the engine's own cut-off
(``ContactParams.cutoff_gap``) is evaluated the same way. The boxes are small (3 d across,
periodic), so the exact unbounded force is not the force in the box at large gaps: the return
flow adds a drag. F_ref = F_exact + box drag, the box drag being F_IBM - F_exact of the finest run
that starts above h = d, between h = d and H_RESOLVED = 0.25 d (resolved there, >= 3 cells) and
frozen below (``BoxDrag``; ``--raw`` leaves it out; the table shows both ratios).

Writes the table between ``<!-- table:squeeze -->`` markers of ``docs/validation_bounce.md`` and
``docs/img/squeeze_force.png``; finished runs are cached in ``runs/validate_squeeze.json``.
``--cells``, ``--reynolds``, ``--gap0`` are read pairwise (one run per cells value).

    NUMBA_NUM_THREADS=2 .venv/bin/python benchmarks/validate_squeeze.py \
        --cells 8 12 16 --reynolds 1 1 2 --gap0 1.4 1.4 0.6
    NUMBA_NUM_THREADS=2 .venv/bin/python benchmarks/validate_squeeze.py --report-only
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

from pipebed.engine.contacts import lubrication_factor  # noqa: E402
from pipebed.engine.contacts.laws import lambda_pp, lambda_pw  # noqa: E402
from pipebed.engine.reference import Squeeze, squeeze_approach  # noqa: E402
from pipebed.engine.rigid import ContactParams  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DIAMETER = 1.0e-3
EPS_SIGMA = 0.001
TABLE_GAPS = (1.0, 0.5, 0.25, 0.125, 0.0625, 0.03, 0.015, 0.0075, 0.003, 0.0015, 0.0005)
"""Gaps h / d of the table (the last is eps_sigma a)."""
H_RESOLVED = 0.25
"""Gap / d below which the box drag is taken constant (3 cells at 12 cells per d)."""


@dataclass
class Run:
    """One resolved approach (``engine.reference.Squeeze`` as plain lists, for the cache)."""

    case: str
    cells: int
    reynolds: float
    grid: list[int]
    dx: float
    mu: float
    speed: float
    """Relative approach velocity U (m/s)."""
    wall_s: float
    steps: int
    gap: list[float] = field(repr=False)
    force: list[float] = field(repr=False)
    """Resolved IBM force resisting the approach of (the first) sphere, N."""
    force_lub: list[float] = field(default_factory=list, repr=False)
    """The engine's lubrication force at the same gaps (its contact kernel), N."""
    gap0: float = 1.4
    """Starting gap / d."""

    @property
    def a(self) -> float:
        return 0.5 * DIAMETER

    @property
    def label(self) -> str:
        return f"{self.cells} cells, Re {self.reynolds:g}"

    @property
    def top(self) -> float:
        """Largest gap / d compared: 1, or 0.3 d below the start (the start-up transient)."""
        return min(1.0, self.gap0 - 0.3)

    def squeeze(self) -> Squeeze:
        return Squeeze(case=self.case, cells=self.cells, reynolds=self.reynolds,
                       grid=tuple(self.grid), dx=self.dx, mu=self.mu, radius=self.a,
                       speed=self.speed, gap=np.array(self.gap), force_ibm=np.array(self.force),
                       force_lub=np.array(self.force_lub))

    def exact(self, h: np.ndarray) -> np.ndarray:
        """Stokes force for gaps h (N): Brenner's wall or free-surface series."""
        return self.squeeze().exact(h)

    def correction(self, h: np.ndarray, c: float) -> np.ndarray:
        """The lubrication force (17) with (19) or (18') for the cut-off h_dx = c dx (N): the
        function the contact kernel evaluates."""
        a, wall = self.a, self.case == "wall"
        eps_dx = c * self.dx / a
        f = [lubrication_factor(x / a, EPS_SIGMA, eps_dx, wall, 1.0) for x in h]
        return 6 * math.pi * self.mu * a * self.speed * np.array(f)


def run_case(case: str, cells: int, reynolds: float, width: float, gap0: float) -> Run:
    """One approach from ``gap0`` d down to eps_sigma a / 2
    (``engine.reference.squeeze_approach``)."""
    start = time.perf_counter()
    r = squeeze_approach(case, cells, reynolds, width, gap0=gap0, gap_end=EPS_SIGMA / 2,
                         diameter=DIAMETER)
    return Run(case=case, cells=cells, reynolds=reynolds, grid=list(r.grid), dx=r.dx, mu=r.mu,
               speed=r.speed, wall_s=time.perf_counter() - start, steps=len(r.gap),
               gap=r.gap.tolist(), force=r.force_ibm.tolist(), force_lub=r.force_lub.tolist(),
               gap0=gap0)


def smoothed(run: Run, h: np.ndarray) -> np.ndarray:
    """F_IBM at gaps h: the recorded force averaged over a window of one cell of travel (the IBM
    force ripples as the markers cross the grid), linearly interpolated in log h."""
    g = np.asarray(run.gap)
    f = np.asarray(run.force)
    out = np.empty(len(h))
    for i, x in enumerate(h):
        half = min(0.5 * run.dx, 0.25 * x)
        sel = np.abs(g - x) <= half
        if sel.sum() >= 3:
            out[i] = f[sel].mean()
        else:
            order = np.argsort(g)
            out[i] = np.interp(math.log(x), np.log(g[order]), f[order])
    return out


def stokes(run: Run) -> float:
    """6 pi mu a U of the run (N)."""
    return 6 * math.pi * run.mu * run.a * run.speed


class BoxDrag:
    """The box's extra drag (F_IBM - F_exact) / (6 pi mu a U) of the finest grid that starts
    above one diameter, as a function of the gap, frozen below H_RESOLVED (where that grid still
    resolves the gap, >= 3 cells): the small periodic box adds a drag that the unbounded exact
    force does not have (the return flow), and it decays as the wall screens the sphere."""

    def __init__(self, runs: list[Run], case: str) -> None:
        self.run = max((r for r in runs if r.case == case and r.top >= 1.0),
                       key=lambda r: (r.cells, -r.reynolds))
        self.h = np.geomspace(H_RESOLVED, 1.0, 12) * DIAMETER
        self.excess = (smoothed(self.run, self.h) - self.run.exact(self.h)) / stokes(self.run)

    def __call__(self, h: np.ndarray) -> np.ndarray:
        return np.interp(np.log(np.maximum(h, self.h[0])), np.log(self.h), self.excess)


def ratios(run: Run, c: float, box: BoxDrag | None, h: np.ndarray
           ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """(F_IBM / F_ref, (F_IBM + correction) / F_ref), F_ref = F_exact + box drag."""
    ref = run.exact(h) + (0.0 if box is None else box(h) * stokes(run))
    f = smoothed(run, h)
    return f / ref, (f + run.correction(h, c)) / ref


_SAMPLES: dict[tuple[int, int], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}


def worst(run: Run, c: float, box: BoxDrag | None) -> float:
    """max |(F_IBM + correction) / F_ref - 1| over 160 gaps from eps_sigma a to ``top`` d."""
    key = (id(run), id(box))
    if key not in _SAMPLES:
        low = max(EPS_SIGMA * 0.5, min(run.gap) / DIAMETER * 1.01)
        h = np.geomspace(low, run.top, 160) * DIAMETER
        ref = run.exact(h) + (0.0 if box is None else box(h) * stokes(run))
        _SAMPLES[key] = (h, ref, smoothed(run, h))
    h, ref, f = _SAMPLES[key]
    return float(np.max(np.abs((f + run.correction(h, c)) / ref - 1.0)))


def engine_cells(run: Run) -> float:
    """The engine's cut-off h_dx / dx for this run (``ContactParams.cutoff_gap``)."""
    params = ContactParams(fluid_dt=1.0, grid_spacing=run.dx)
    return params.cutoff_gap(run.case == "wall", run.a) / run.dx


def power_fit(cells: list[float], c: list[float]) -> tuple[float, float]:
    """(c_8, q) of c = c_8 (N / 8)^q, least squares in log."""
    if len(set(cells)) < 2:
        return float(np.mean(c)), 0.0
    q, b = np.polyfit(np.log(np.asarray(cells) / 8.0), np.log(c), 1)
    return float(math.exp(b)), float(q)


SWITCHES = ((math.inf, 1.0), (3.0, 3.0), (2.0, 4.0), (4.0, 4.0))
"""(p, reach / h_dx) of the switch-on forms compared: the sharp (17) (p = oo, the correction
ending at h_dx) and the smooth (17') with other powers; the engine's is (3, 3)."""


def switched(run: Run, h: np.ndarray, c: float, power: float, reach: float) -> np.ndarray:
    """The correction (17') with the power ``power`` and the reach ``reach`` h_dx (N), for
    comparing switch-on forms; (3, 3) is ``Run.correction``, (oo, 1) the sharp (17)."""
    a, wall = run.a, run.case == "wall"
    e_dx = c * run.dx / a

    def lam(e: float) -> float:
        return lambda_pw(e, 1.0) if wall else lambda_pp(e, 1.0)

    def resolved(e: float) -> float:
        return max(e, e_dx) if math.isinf(power) else (e**power + e_dx**power) ** (1 / power)

    e_r = reach * e_dx
    f = [0.0 if x / a >= e_r else lam(max(x / a, EPS_SIGMA)) - lam(resolved(max(x / a, EPS_SIGMA)))
         - lam(e_r) + lam(resolved(e_r)) for x in h]
    return stokes(run) * np.array(f)


def switch_table(runs: list[Run], box: BoxDrag | None, case: str) -> list[str]:
    """Largest error with the best c of each run alone, for each form of ``SWITCHES``."""
    sel = sorted((r for r in runs if r.case == case), key=lambda r: (r.cells, r.reynolds))
    lines = [f"{case}, largest error with the best c of each run alone, by switch-on form:", "",
             "| form | " + " | ".join(r.label for r in sel) + " |",
             "| --- " + "| ---: " * len(sel) + "|"]
    for power, reach in SWITCHES:
        name = ("sharp (17)" if math.isinf(power)
                else f"(17'), p = {power:g}, to {reach:g} h_dx")
        cells = []
        for r in sel:
            low = max(EPS_SIGMA * 0.5, min(r.gap) / DIAMETER * 1.01)
            h = np.geomspace(low, r.top, 120) * DIAMETER
            ref = r.exact(h) + (0.0 if box is None else box(h) * stokes(r))
            f = smoothed(r, h)
            err, c = min((float(np.max(np.abs((f + switched(r, h, c, power, reach)) / ref - 1))), c)
                         for c in np.linspace(0.2, 2.0, 91))
            cells.append(f"{err * 100:.1f} % (c {c:.2f})")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return [*lines, ""]


def cutoff(runs: list[Run], case: str, box: BoxDrag | None) -> tuple[float, float]:
    """(c, worst error): the c in 0.05 ... 3 that minimises the largest error over all grids."""
    sel = [r for r in runs if r.case == case]
    cs = np.linspace(0.05, 3.0, 119)
    err = [max(worst(r, c, box) for r in sel) for c in cs]
    k = int(np.argmin(err))
    return float(cs[k]), float(err[k])


def report(runs: list[Run], doc: Path, img: Path, raw: bool) -> str:
    lines = []
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8))
    for ax, case in zip(axes, ("wall", "pair"), strict=True):
        sel = sorted((r for r in runs if r.case == case), key=lambda r: (r.cells, r.reynolds))
        if not sel:
            continue
        box = None if raw else BoxDrag(runs, case)
        c_best, err_best = cutoff(runs, case, box)
        drag = "" if box is None else (
            f"box drag from the {box.run.label} run: " + ", ".join(
                f"{x:.2f}" for x in box.excess[::-3]) + " x 6 pi mu a U at h / d = "
            + ", ".join(f"{x / DIAMETER:.2f}" for x in box.h[::-3]) + "; ")
        alone = [cutoff([r], case, box) for r in sel]
        c8, q = power_fit([r.cells for r in sel], [c for c, _ in alone])
        lines.append(
            f"**{case}**: {drag}one c for all runs: {c_best:.2f} (largest error "
            f"{err_best * 100:.1f} %); best c of each run alone (largest error): "
            + ", ".join(f"{c:.2f} ({e * 100:.1f} %, {r.label})"
                        for r, (c, e) in zip(sel, alone, strict=True))
            + f"; fit c = {c8:.2f} (N / 8)^{q:.2f}. The engine's cut-off "
            + ", ".join(f"{engine_cells(r):.2f} dx: largest error "
                        f"{worst(r, engine_cells(r), box) * 100:.1f} % ({r.label})" for r in sel)
            + ".")
        lines.append("")
        lines.extend(switch_table(runs, box, case))
        head = "| h / d | " + " | ".join(
            f"{r.label}: IBM raw | IBM | IBM + lub" for r in sel) + " |"
        lines.append(head)
        lines.append("| ---: " + "| ---: | ---: | ---: " * len(sel) + "|")
        for hd in TABLE_GAPS:
            h = np.array([hd * DIAMETER])
            row = f"| {hd:g} "
            for r in sel:
                if h[0] < min(r.gap) or hd > r.top:
                    row += "| - | - | - "
                    continue
                rr = smoothed(r, h)[0] / r.exact(h)[0]
                ri, rl = ratios(r, engine_cells(r), box, h)
                row += f"| {rr:.3f} | {ri[0]:.3f} | {rl[0]:.3f} "
            lines.append(row + "|")
        lines.append("")
        lines.append("| cells per d | grid | dx (m) | Re | start h / d | steps | wall s |")
        lines.append("| ---: | --- | ---: | ---: | ---: | ---: | ---: |")
        for r in sel:
            lines.append(f"| {r.cells} | {'x'.join(map(str, r.grid))} | {r.dx:.3e} | "
                         f"{r.reynolds:g} | {r.gap0:g} | {r.steps} | {r.wall_s:.0f} |")
        lines.append("")
        h = np.geomspace(EPS_SIGMA * 0.5, 1.0, 200) * DIAMETER
        for r in sel:
            hh = h[(h >= min(r.gap)) & (h <= r.top * DIAMETER)]
            ri, rl = ratios(r, engine_cells(r), box, hh)
            (line,) = ax.semilogx(hh / DIAMETER, ri, ":", lw=1)
            ax.semilogx(hh / DIAMETER, rl, "-", color=line.get_color(),
                        label=f"{r.label} (dotted: IBM only)")
            ax.axvline(engine_cells(r) * r.dx / DIAMETER, color=line.get_color(), lw=0.5, ls="--")
        ax.axhspan(0.9, 1.1, color="0.9")
        ax.axhline(1.0, color="k", lw=0.5)
        ax.set_ylim(0.0, 1.4)
        ax.set_xlabel("gap h / d")
        ax.set_ylabel("F / F_ref" + ("" if raw else " (F_ref = exact + box drag)"))
        ref = "Brenner" if case == "wall" else "two spheres (Brenner free surface)"
        ax.set_title(f"{case}: {ref} (dashed: the engine's h_dx)")
        ax.legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    img.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(img, dpi=110)
    table = "\n".join(lines)
    if doc.exists():
        text = doc.read_text()
        start, end = "<!-- table:squeeze -->", "<!-- /table:squeeze -->"
        if start in text:
            a = text.index(start) + len(start)
            b = text.index(end)
            doc.write_text(text[:a] + "\n" + table + "\n" + text[b:])
    return table


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cells", type=int, nargs="+", default=[8, 12, 16])
    ap.add_argument("--case", nargs="+", default=["wall", "pair"], choices=["wall", "pair"])
    ap.add_argument("--reynolds", type=float, nargs="+", default=[1.0, 1.0, 2.0],
                    help="U d / nu, one value or one per --cells")
    ap.add_argument("--gap0", type=float, nargs="+", default=[1.4, 1.4, 0.6],
                    help="starting gap / d, one value or one per --cells")
    ap.add_argument("--width", type=float, default=3.0)
    ap.add_argument("--cache", type=Path, default=ROOT / "runs/validate_squeeze.json")
    ap.add_argument("--rerun", action="store_true")
    ap.add_argument("--report-only", action="store_true")
    ap.add_argument("--raw", action="store_true", help="no box-drag offset in F_ref")
    ap.add_argument("--doc", type=Path, default=ROOT / "docs/validation_bounce.md")
    ap.add_argument("--img", type=Path, default=ROOT / "docs/img/squeeze_force.png")
    args = ap.parse_args()
    cache = json.loads(args.cache.read_text()) if args.cache.exists() else {}
    n = len(args.cells)
    res = args.reynolds * n if len(args.reynolds) == 1 else args.reynolds
    gaps = args.gap0 * n if len(args.gap0) == 1 else args.gap0
    specs = list(zip(args.cells, res, gaps, strict=True))
    runs = []
    for case in args.case:
        for cells, re_, gap0 in specs:
            key = f"{case}_c{cells}_re{re_:g}_w{args.width:g}_g{gap0:g}"
            if args.report_only and key not in cache:
                continue
            if key not in cache or args.rerun:
                r = run_case(case, cells, re_, args.width, gap0)
                print(f"{key}: {r.steps} steps, {r.wall_s:.0f} s", flush=True)
                cache[key] = asdict(r)
                args.cache.parent.mkdir(parents=True, exist_ok=True)
                args.cache.write_text(json.dumps(cache))
            runs.append(Run(**cache[key]))
    print(report(runs, args.doc, args.img, args.raw))


if __name__ == "__main__":
    main()
