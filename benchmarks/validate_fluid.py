"""Fluid validation: writes docs/validation_fluid.md and docs/img/pipe_convergence.png.

    .venv/bin/python benchmarks/validate_fluid.py

Laminar pipe flow (scenes/poiseuille.toml, the wall not aligned with the grid) at
D/dx = 20 ... 60 from a plug to the steady state; plane channels; Taylor-Green space and time
orders. CI runs the small-grid versions of the same checks (tests/test_fluid.py).
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from pipebed.engine.reference import (  # noqa: E402
    fitted_order,
    plane_channel,
    poiseuille_pipe,
    taylor_green,
)
from pipebed.engine.scene import Scene  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    lines = ["# Fluid validation", "",
             "Command: `.venv/bin/python benchmarks/validate_fluid.py` (2-core machine).", ""]
    base = Scene.from_file(ROOT / "scenes" / "poiseuille.toml")
    lines += ["## Laminar pipe flow (Poiseuille), seamless virtual boundary", "",
              "Reference: u = 2 U_b (1 - (r/R)^2), -dp/dx = 32 mu U_b / D^2 (Re_b = 100). "
              "Interpolation along the grid line most aligned with the wall normal.", "",
              "| D/dx | L2 error / U_b | dp/dx / analytic | flow-rate error | steps | wall s |",
              "| --- | --- | --- | --- | --- | --- |"]
    runs = []
    for cells in (20, 30, 40, 60):
        t0 = time.perf_counter()
        r = poiseuille_pipe(base, cells)
        runs.append(r)
        lines.append(f"| {cells} | {r.l2_error:.3e} | {r.pressure_gradient_ratio:.5f} | "
                     f"{r.flow_rate_error:.1e} | {r.steps} | {time.perf_counter() - t0:.1f} |")
    h = [1.0 / r.cells_per_diameter for r in runs]
    e = [r.l2_error for r in runs]
    lines += ["", f"Fitted order of the L2 error: **{fitted_order(h, e):.2f}**; of the "
              f"pressure-gradient error: "
              f"**{fitted_order(h, [abs(r.pressure_gradient_ratio - 1) for r in runs]):.2f}**.",
              ""]
    fig, ax = plt.subplots(figsize=(5, 4))
    ax.loglog([r.cells_per_diameter for r in runs], e, "o-", label="L2 error of u")
    ax.loglog([r.cells_per_diameter for r in runs],
              [abs(r.pressure_gradient_ratio - 1) for r in runs], "s-", label="|dp/dx error|")
    ref = [e[0] * (runs[0].cells_per_diameter / r.cells_per_diameter) ** 2 for r in runs]
    ax.loglog([r.cells_per_diameter for r in runs], ref, "k--", label="second order")
    ax.set_xlabel("D / dx")
    ax.set_ylabel("relative error")
    ax.legend()
    fig.tight_layout()
    fig.savefig(ROOT / "docs" / "img" / "pipe_convergence.png", dpi=110)
    lines += ["![pipe convergence](img/pipe_convergence.png)", ""]

    lines += ["## Plane channel (box walls on cell faces)", "",
              "| axis | H/dx | L2 error / U_b | dp/dx / analytic |", "| --- | --- | --- | --- |"]
    for axis in ("y", "z"):
        rs = [plane_channel(axis, c) for c in (8, 16, 32)]
        for r in rs:
            lines.append(f"| {axis} | {r.cells} | {r.l2_error:.3e} | "
                         f"{r.pressure_gradient_ratio:.5f} |")
        lines.append(f"| {axis} | order | "
                     f"{fitted_order([1 / r.cells for r in rs], [r.l2_error for r in rs]):.2f} "
                     "| |")
    lines += [""]

    nu = 1.0
    dt = 0.05 * (2 * math.pi / 32) ** 2
    tg = [taylor_green(n, nu, 0.1, dt) for n in (8, 16, 32)]
    lines += ["## Taylor-Green vortex (triply periodic, low Reynolds number)", "",
              "| n | max error / U | max div dx / U |", "| --- | --- | --- |"]
    lines += [f"| {round(2 * math.pi / r.dx)} | {r.error:.3e} | {r.max_divergence:.1e} |"
              for r in tg]
    order = fitted_order([r.dx for r in tg], [r.error for r in tg])
    lines += ["", f"Spatial order: **{order:.2f}**.", ""]
    n = 16
    dx = 2 * math.pi / n
    ref = taylor_green(n, nu, 0.2, 0.0025 * dx * dx).u
    dts = [f * dx * dx for f in (0.12, 0.06, 0.03, 0.015)]
    errs = [float(abs(taylor_green(n, nu, 0.2, d).u - ref).max()) for d in dts]
    lines += ["| dt nu / dx^2 | error against dt/dx^2 = 0.0025 |", "| --- | --- |"]
    lines += [f"| {d / dx / dx:.3f} | {err:.3e} |" for d, err in zip(dts, errs, strict=True)]
    lines += ["", f"Time order (RK3 with the SMAC pressure split): "
              f"**{fitted_order(dts, errs):.2f}**.", ""]
    (ROOT / "docs" / "validation_fluid.md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
