"""``pipebed plot`` (engine/plots.py) on synthetic stores written through the engine's writer."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_viewer import SERIES, U_B, D, SyntheticStore

from pipebed.engine import plots
from pipebed.engine.store import read_attrs

AVERAGE_FROM = 0.2


def _store(path: Path) -> SyntheticStore:
    """A pipe store whose pressure gradient starts with a spike 20 times its later level."""
    store = SyntheticStore(path, n_large=20, n_small=20)
    store.writer.set_attrs(
        scene={**read_attrs(store.writer.root)["scene"], "run": {"steps": 100,
                                                          "average_from_t_star": AVERAGE_FROM}}
    )
    zeros = np.zeros_like(store.pos0)
    for f in range(40):
        t = f * 1.0e-3
        t_star = t * U_B / D
        series = {name: 0.0 for name in SERIES}
        series["pressure_gradient"] = -(1000.0 + 50.0 * np.sin(f) + 2.0e4 * np.exp(-t_star / 0.02))
        series["mean_velocity_large"] = 0.5 * U_B
        particles = {"position": store.pos0, "velocity": zeros, "angular_velocity": zeros,
                     "hydrodynamic_force": zeros}
        store.writer.append_frame(t, t_star, 10 * f, particles, series)
    store.write_stats()
    store.finish()
    return store


@pytest.fixture
def figures(monkeypatch: pytest.MonkeyPatch) -> list[Any]:
    """The figures plot_store makes, kept for inspection."""
    kept: list[Any] = []
    close = plots.plt.close

    def keep(fig: Any) -> None:
        kept.append(fig)
        close(fig)

    monkeypatch.setattr(plots.plt, "close", keep)
    return kept


def test_two_stores_of_one_scene_do_not_overwrite(tmp_path: Path) -> None:
    out = tmp_path / "png"
    first = plots.plot_store(_store(tmp_path / "fine.zarr").path, out)
    second = plots.plot_store(_store(tmp_path / "coarse.zarr").path, out)
    names = sorted(p.name for p in first + second)
    assert names == sorted(f"{s}_{k}.png" for s in ("fine", "coarse")
                           for k in ("maps", "velocity", "snapshot"))
    assert all(p.stat().st_size > 0 for p in first + second)
    assert plots.output_prefix(tmp_path / "jobs" / "abc123" / "store.zarr") == "abc123_store"


def test_labels_window_transient_and_true_size(tmp_path: Path, figures: list[Any]) -> None:
    store = _store(tmp_path / "run.zarr")
    plots.plot_store(store.path, tmp_path)
    maps, series, snapshot = figures

    # Colour bars name the quantity and its unit; the title states the averaging window.
    labels = [ax.get_ylabel() for ax in maps.axes if ax.get_label() == "<colorbar>"]
    assert labels.count("solid volume fraction $\\phi$ (–)") == 2
    assert labels.count("mean streamwise particle velocity $u_p / U_b$ (–)") == 2
    assert f"averaged over t* = {AVERAGE_FROM:.4g} to" in maps.get_suptitle()

    # The start-up spike (2e4 Pa/m) does not set the pressure panel's limits: the
    # post-transient signal (1000 +- 50 Pa/m) fills it; the window is in the title.
    velocity, pressure = series.axes
    low, high = pressure.get_ylim()
    assert 900 < low < 950 and 1050 < high < 1100
    assert f"averaged over t* = {AVERAGE_FROM:.4g}" in velocity.get_title()
    assert "grey: start-up" in velocity.get_title()

    # Spheres are circles of their diameter in data units (mm), not marker points.
    for ax in snapshot.axes:
        spheres = ax.collections[0]
        assert spheres._units == "xy"
        np.testing.assert_allclose(np.sort(spheres.get_widths()), np.sort(store.diameter * 1e3))
        assert ax.get_aspect() == 1.0
