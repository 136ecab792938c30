"""``pipebed plot``: PNGs of the paper's figure types from a result store.

Each file name starts with the store's name (``runs/case1_fine.zarr`` gives ``case1_fine_*.png``),
so that two stores of one scene plotted into one folder do not overwrite each other:

- ``<store>_maps.png``: per species, the time- and x-averaged solid volume fraction and mean
  streamwise particle velocity over the pipe cross-section (the paper's Figs. 7, 8, 10, 11),
  with the averaging window in the title and labelled colour bars;
- ``<store>_velocity.png``: mean streamwise particle velocity per species and the pressure
  gradient against t* (Fig. 13); the start-up transient (before ``run.average_from_t_star``, or
  the first fifth of the run where the scene averages from the start) is greyed and left out of
  the pressure panel's y-limits; the averaging window and its means are marked;
- ``<store>_snapshot.png``: the particles of the last frame seen from the side (x, z) and end-on
  (y, z), each sphere a circle of its true diameter in data units, nearer spheres in front.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import zarr  # noqa: E402
from matplotlib.collections import EllipseCollection  # noqa: E402

from .series import MEAN_VELOCITY, PRESSURE_GRADIENT, units  # noqa: E402
from .store import read_attrs  # noqa: E402

TRANSIENT_FRACTION = 0.2
"""Share of the run greyed as start-up where the scene averages from t* = 0."""
GENERIC_STORE_NAMES = ("store", "result", "results", "out", "run")
"""Store names that say nothing (the server's ``jobs/ID/store.zarr``): prefixed by the folder."""


@dataclass(frozen=True)
class Window:
    """The time window of the averages, in the plots' time unit (t* with a flow, else s)."""

    start: float
    end: float
    label: str  # "t*" or "t"
    unit: str  # "" or " s"
    transient_end: float
    frames: int

    def text(self) -> str:
        return (
            f"averaged over {self.label} = {self.start:.4g} to {self.end:.4g}{self.unit}"
            f" ({self.frames} frames)"
        )


def output_prefix(store: Path) -> str:
    """The store's name without ``.zarr``; a generic one gets its folder's name in front."""
    stem = store.name.removesuffix("/").removesuffix(".zarr") or store.stem
    if stem in GENERIC_STORE_NAMES and store.parent.name:
        return f"{store.parent.name}_{stem}"
    return stem


def _window(attrs: dict[str, Any], times: np.ndarray, flow: bool) -> Window:
    run = attrs["scene"].get("run", {})
    start = float(run.get("average_from_t_star", 0.0))
    end = float(times[-1]) if len(times) else 0.0
    frames = int((attrs.get("summary") or {}).get("averaged_frames", np.sum(times >= start)))
    transient = start if start > 0 else TRANSIENT_FRACTION * end
    return Window(start, end, "t*" if flow else "t", "" if flow else " s", transient, frames)


def plot_store(store: Path, out: Path | None = None) -> list[Path]:
    """Write the PNGs of ``store`` into ``out`` (default: the store's folder); their paths."""
    store = Path(store)
    root = zarr.open_group(str(store), mode="r")
    attrs = read_attrs(root)
    scene, domain = attrs["scene"], attrs["domain"]
    species = attrs.get("species", [])
    name = scene.get("name", store.stem)
    prefix = output_prefix(store)
    out = out or store.parent
    out.mkdir(parents=True, exist_ok=True)
    u_b = abs((scene.get("flow") or {}).get("bulk_velocity", 0.0))
    d_ref = domain.get("diameter") or max(
        (s["diameter"] for s in scene.get("species", [])), default=1.0
    )
    time = root["time"][...]
    t_star = time * u_b / d_ref if u_b else time
    window = _window(attrs, t_star, bool(u_b))
    written = []
    if "concentration" in root["stats"]:
        written.append(_maps(root, domain, species, u_b, name, window, out / f"{prefix}_maps.png"))
    written.append(
        _series(root["series"], species, u_b, t_star, name, window, out / f"{prefix}_velocity.png")
    )
    if root["particles"]["position"].shape[0]:
        path = out / f"{prefix}_snapshot.png"
        written.append(_snapshot(root, domain, species, name, t_star[-1], window, path))
    return written


def _maps(
    root: zarr.Group,
    domain: dict[str, Any],
    species: list[str],
    u_b: float,
    name: str,
    window: Window,
    path: Path,
) -> Path:
    stats = root["stats"]
    conc = stats["concentration"][...]
    vel = stats["streamwise_velocity"][...]
    dx = domain.get("dx") or domain["lengths"][1] / conc.shape[1]
    extent = [0, conc.shape[1] * dx * 1e3, 0, conc.shape[2] * dx * 1e3]
    velocity_label = (
        "mean streamwise particle velocity $u_p / U_b$ (–)"
        if u_b
        else "mean streamwise particle velocity $u_p$ (m/s)"
    )
    fig, axes = plt.subplots(len(species), 2, figsize=(10, 4.2 * len(species)), squeeze=False)
    for s, sp in enumerate(species):
        panels = (
            (axes[s, 0], conc[s], "solid volume fraction $\\phi$ (–)", "solid fraction"),
            (axes[s, 1], vel[s] / (u_b or 1.0), velocity_label, "particle velocity"),
        )
        for ax, data, label, title in panels:
            im = ax.imshow(data.T, origin="lower", extent=extent, cmap="viridis")
            if domain.get("diameter"):
                c = [x * 1e3 for x in domain["centre"]]
                ax.add_patch(
                    plt.Circle(c, domain["diameter"] / 2 * 1e3, fill=False, color="0.3", lw=1)
                )
            ax.set_title(f"{sp}: {title}", fontsize=10)
            ax.set_xlabel("y (mm)")
            ax.set_ylabel("z (mm)")
            ax.set_aspect("equal")
            fig.colorbar(im, ax=ax, shrink=0.9).set_label(label)
    fig.suptitle(f"{name}: time- and x-averaged cross-section, {window.text()}", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _limits(values: np.ndarray) -> tuple[float, float] | None:
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return None
    lo, hi = float(finite.min()), float(finite.max())
    pad = 0.1 * (hi - lo) if hi > lo else 0.1 * max(abs(hi), 1e-12)
    return lo - pad, hi + pad


def _series(
    series: zarr.Group,
    species: list[str],
    u_b: float,
    t: np.ndarray,
    name: str,
    window: Window,
    path: Path,
) -> Path:
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True)
    steady = t >= window.transient_end
    averaged = t >= window.start
    for ax in (ax1, ax2):
        ax.axvspan(t[0] if len(t) else 0.0, window.transient_end, color="0.9", zorder=0)
    for s, sp in enumerate(species):
        key = MEAN_VELOCITY.format(species=sp)
        if key in series:
            u = series[key][...] / (u_b or 1.0)
            colour = f"C{s}"
            ax1.plot(t, u, color="0.6", lw=1)
            ax1.plot(t[steady], u[steady], color=colour, label=sp)
            if averaged.any():
                ax1.hlines(u[averaged].mean(), window.start, window.end, colors=colour, ls="--",
                           lw=1)
    ax1.set_ylabel("mean $u_p / U_b$ (–)" if u_b else f"mean $u_p$ ({units(MEAN_VELOCITY)})")
    dpdx = -series[PRESSURE_GRADIENT][...]
    dpdx_units = units(PRESSURE_GRADIENT)
    ax2.plot(t, dpdx, color="0.6", lw=1, label="start-up (greyed)")
    ax2.plot(t[steady], dpdx[steady], color="C3", label="$-dp/dx$")
    if averaged.any():
        mean = float(dpdx[averaged].mean())
        ax2.hlines(mean, window.start, window.end, colors="k", ls="--", lw=1,
                   label=f"mean {mean:.4g} {dpdx_units}")
    limits = _limits(dpdx[steady]) if steady.sum() > 1 else None
    if limits is not None:
        ax2.set_ylim(*limits)
    ax2.set_ylabel(f"$-dp/dx$ ({dpdx_units})")
    ax2.set_xlabel("$t^* = t U_b / D$ (–)" if u_b else "t (s)")
    ax2.legend(fontsize=8, loc="best")
    if species:
        ax1.legend(fontsize=8, loc="best")
    transient = (
        f"grey: start-up before {window.label} = {window.transient_end:.4g}{window.unit}"
        + (" (first fifth of the run)" if window.start == 0 else "")
    )
    ax1.set_title(f"{name}: {window.text()}, dashed: the means\n{transient}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _snapshot(
    root: zarr.Group,
    domain: dict[str, Any],
    species: list[str],
    name: str,
    t_last: float,
    window: Window,
    path: Path,
) -> Path:
    """Side (x, z) and end-on (y, z) views; each sphere a circle of its diameter in data units,
    drawn far to near so that the nearer ones are in front."""
    pos = root["particles"]["position"][-1] * 1e3
    kind = root["particles"]["species"][...]
    size = root["particles"]["diameter"][...] * 1e3
    lx, ly, lz = (x * 1e3 for x in domain["lengths"])
    colours = plt.cm.tab10(np.arange(max(len(species), 1)) % 10)
    width = 4.0 * (lx + ly) / lz
    fig, (side, end) = plt.subplots(
        1, 2, figsize=(min(16.0, max(8.0, width)), 4.2), width_ratios=[lx, ly]
    )
    for ax, (a, b), depth in ((side, (0, 2), 1), (end, (1, 2), 0)):
        order = np.argsort(-pos[:, depth])
        ax.add_collection(
            EllipseCollection(
                size[order],
                size[order],
                np.zeros(len(order)),
                units="xy",
                offsets=pos[order][:, [a, b]],
                offset_transform=ax.transData,
                facecolors=colours[kind[order] % len(colours)],
                edgecolors="k",
                linewidths=0.3,
            )
        )
        ax.set_aspect("equal")
        ax.set_ylim(0, lz)
    side.set_xlim(0, lx)
    end.set_xlim(0, ly)
    if domain.get("diameter"):
        c = [x * 1e3 for x in domain["centre"]]
        r = domain["diameter"] / 2 * 1e3
        end.add_patch(plt.Circle(c, r, fill=False, color="0.3", lw=1))
        for z in (c[1] - r, c[1] + r):
            side.axhline(z, color="0.3", lw=1)
    side.set_xlabel("x (mm), flow →")
    side.set_ylabel("z (mm)")
    side.set_title("side view (seen from -y)", fontsize=10)
    end.set_xlabel("y (mm)")
    end.set_ylabel("z (mm)")
    end.set_title("end-on (seen from -x)", fontsize=10)
    for s, sp in enumerate(species):
        side.scatter([], [], color=colours[s], label=sp)
    if species:
        side.legend(fontsize=8, loc="upper right")
    label = f"{window.label} = {t_last:.4g}{window.unit}"
    fig.suptitle(f"{name}: particles at {label}, at their true size", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
