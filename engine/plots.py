"""``pipebed plot``: PNGs of the paper's figure types from a result store.

- ``<name>_maps.png``: per species, the time- and x-averaged solid fraction and mean streamwise
  particle velocity over the pipe cross-section (the paper's Figs. 7, 8, 10, 11);
- ``<name>_velocity.png``: mean streamwise particle velocity per species against t* (Fig. 13),
  with the pressure gradient;
- ``<name>_snapshot.png``: a 3D view of the particles of the last frame (Figs. 9, 12).
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import zarr  # noqa: E402


def plot_store(store: Path, out: Path | None = None) -> list[Path]:
    root = zarr.open_group(str(store), mode="r")
    attrs = dict(root.attrs)
    scene, domain = attrs["scene"], attrs["domain"]
    species = attrs.get("species", [])
    name = scene.get("name", store.stem)
    out = out or store.parent
    out.mkdir(parents=True, exist_ok=True)
    u_b = abs(scene.get("flow", {}).get("bulk_velocity", 0.0))
    d_ref = domain.get("diameter") or max((s["diameter"] for s in scene.get("species", [])),
                                         default=1.0)
    time = root["time"][...]
    t_star = time * u_b / d_ref if u_b else time
    written = []

    if "concentration" in root["stats"]:
        conc = root["stats"]["concentration"][...]
        vel = root["stats"]["streamwise_velocity"][...]
        dx = domain["dx"]
        extent = [0, conc.shape[1] * dx * 1e3, 0, conc.shape[2] * dx * 1e3]
        fig, axes = plt.subplots(len(species), 2, figsize=(9, 4 * len(species)), squeeze=False)
        for s, sp in enumerate(species):
            for ax, data, label in ((axes[s, 0], conc[s], "solid fraction"),
                                    (axes[s, 1], vel[s] / (u_b or 1.0),
                                     "u_p / U_b" if u_b else "u_p (m/s)")):
                im = ax.imshow(data.T, origin="lower", extent=extent, cmap="viridis")
                if "diameter" in domain:
                    c = [x * 1e3 for x in domain["centre"]]
                    ax.add_patch(plt.Circle(c, domain["diameter"] / 2 * 1e3, fill=False,
                                            color="w", lw=1))
                ax.set_title(f"{sp}: {label}")
                ax.set_xlabel("y (mm)")
                ax.set_ylabel("z (mm)")
                fig.colorbar(im, ax=ax)
        fig.tight_layout()
        path = out / f"{name}_maps.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)

    series = root["series"]
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for sp in species:
        key = f"mean_velocity_{sp}"
        if key in series:
            ax1.plot(t_star, series[key][...] / (u_b or 1.0), label=sp)
    ax1.set_ylabel("mean u_p / U_b" if u_b else "mean u_p (m/s)")
    if species:
        ax1.legend()
    ax2.plot(t_star, -series["pressure_gradient"][...])
    ax2.set_ylabel("-dp/dx (Pa/m)")
    ax2.set_xlabel("t* = t U_b / D" if u_b else "t (s)")
    fig.tight_layout()
    path = out / f"{name}_velocity.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    written.append(path)

    if root["particles"]["position"].shape[0]:
        pos = root["particles"]["position"][-1] * 1e3
        kind = root["particles"]["species"][...]
        size = root["particles"]["diameter"][...]
        fig = plt.figure(figsize=(10, 4))
        ax = fig.add_subplot(projection="3d")
        colours = plt.cm.tab10(np.arange(max(len(species), 1)))
        for s, sp in enumerate(species):
            sel = kind == s
            ax.scatter(pos[sel, 0], pos[sel, 1], pos[sel, 2], s=(size[sel] * 1e3 * 18) ** 2,
                       color=colours[s], label=sp, depthshade=True)
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("y (mm)")
        ax.set_zlabel("z (mm)")
        ax.set_box_aspect([domain["lengths"][0], domain["lengths"][1], domain["lengths"][2]])
        ax.set_title(f"{name}: t* = {t_star[-1]:.2f}")
        ax.legend()
        path = out / f"{name}_snapshot.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    return written
