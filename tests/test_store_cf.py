"""The store describes itself (CF): every group opens alone in xarray with time, t* and step as
coordinates of its frames, every variable and coordinate has units and a long name, labels name
the species and the vector components, each group round-trips through netCDF, and the restart
checkpoint stays out of the data tree."""

from __future__ import annotations

import math
from pathlib import Path

import cf_xarray  # noqa: F401 (the .cf accessor)
import matplotlib
import numpy as np
import pytest
import xarray as xr
import zarr
from test_server import tiny_scene

from pipebed.engine import Scene, run, series
from pipebed.engine.store import JSON_ATTRIBUTES, has_checkpoint, read_attrs

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

GROUPS = ("/", "particles", "series", "stats", "fields")
FRAMED = {"/": "frame", "particles": "frame", "series": "frame", "fields": "snapshot"}


def small_scene(particles: bool = True) -> Scene:
    data = tiny_scene(steps=12, name="cf")
    data["run"].update(output_interval=1e-3, field_interval=4e-3)
    data["numerics"] = {"dx": 1.25e-4, "dt": 5e-4, "particle_substeps": 5}
    if not particles:
        del data["species"], data["particles"]
    return Scene.model_validate(data)


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("cf") / "cf.zarr"
    run(small_scene(), out)
    return out


def open_group(store: Path, group: str) -> xr.Dataset:
    return xr.open_zarr(store, group=None if group == "/" else group)


@pytest.mark.parametrize("group", GROUPS)
def test_every_variable_and_coordinate_has_units_and_a_long_name(store: Path, group: str):
    ds = open_group(store, group)
    assert ds.variables, group
    for name, var in ds.variables.items():
        assert isinstance(var.attrs.get("units"), str) and var.attrs["units"], (group, name)
        assert isinstance(var.attrs.get("long_name"), str) and var.attrs["long_name"], (group, name)


@pytest.mark.parametrize("group", [g for g in GROUPS if g in FRAMED])
def test_time_t_star_and_step_are_coordinates_of_the_frames_of_every_group(store: Path,
                                                                          group: str):
    ds = open_group(store, group)
    dim = FRAMED[group]
    root = xr.open_zarr(store)
    for name in ("time", "t_star", "step"):
        assert name in ds.coords and ds[name].dims == (dim,), (group, name)
    assert ds.cf.axes["T"] == [dim]  # cf-xarray finds the time axis
    np.testing.assert_array_equal(ds[dim].values, ds["time"].values)
    np.testing.assert_allclose(ds["t_star"].values, ds["time"].values * 0.01 / 5.0e-4)
    if dim == "frame":
        np.testing.assert_array_equal(ds["step"].values, root["step"].values)
    assert np.all(np.diff(ds["time"].values) > 0)


def test_a_series_plots_against_time_with_a_labelled_axis(store: Path):
    series_group = xr.open_zarr(store, group="series")
    fig = plt.figure()
    (line,) = series_group.pressure_gradient.plot()
    ax = fig.axes[0]
    np.testing.assert_array_equal(line.get_xdata(), series_group["time"].values)
    assert ax.get_xlabel() == "simulated time [s]"
    assert ax.get_ylabel().endswith("[Pa/m]")
    plt.close(fig)


def test_species_and_vector_components_are_labelled(store: Path):
    particles = xr.open_zarr(store, group="particles")
    assert list(particles["xyz"].values) == ["x", "y", "z"]
    assert particles["position"].sel(xyz="z").dims == ("frame", "particle")
    assert particles["species"].attrs["flag_meanings"] == "grain"
    stats = xr.open_zarr(store, group="stats")
    assert list(stats["species"].values) == ["grain"]
    assert stats["concentration"].sel(species="grain").dims == ("y", "z")
    for axis, name in (("Y", "y"), ("Z", "z")):
        assert stats.cf.axes[axis] == [name] and stats[name].attrs["units"] == "m"
    np.testing.assert_allclose(stats["y"].values, (np.arange(12) + 0.5) * 1.25e-4)
    fields = xr.open_zarr(store, group="fields")
    np.testing.assert_allclose(fields["x_face"].values, (np.arange(12) + 1) * 1.25e-4)


def test_the_statistics_carry_their_averaging_window(store: Path):
    stats = xr.open_zarr(store, group="stats")
    frames = xr.open_zarr(store)
    for name in ("concentration", "streamwise_velocity"):
        attrs = stats[name].attrs
        assert attrs["cell_methods"] == "time: mean x: mean"
        assert attrs["averaging_time_units"] == "s"
        assert attrs["averaging_start_time"] == frames["time"].values[0]
        assert attrs["averaging_end_time"] == frames["time"].values[-1]
        assert attrs["averaging_end_t_star"] == pytest.approx(frames["t_star"].values[-1])
        assert attrs["averaged_frames"] == frames.sizes["frame"]


def test_root_attributes_are_netcdf_safe_and_read_back_through_one_helper(store: Path):
    raw = dict(zarr.open_group(str(store), mode="r").attrs)
    for key, value in raw.items():
        assert isinstance(value, str | int | float) and not isinstance(value, bool), key
    attrs = read_attrs(zarr.open_group(str(store), mode="r"))
    assert JSON_ATTRIBUTES not in attrs
    assert attrs["scene"]["name"] == "cf" and attrs["species"] == ["grain"]
    assert attrs["units"]["position"] == "m" and attrs["status"] == "finished"
    assert attrs["summary"]["steps"] == 12 and attrs["Conventions"].startswith("CF-")
    # xarray reads the group's CF ``coordinates`` attribute into the dataset's coordinates
    assert read_attrs(xr.open_zarr(store)) == {k: v for k, v in attrs.items()
                                               if k != "coordinates"}


@pytest.mark.parametrize("group", GROUPS)
def test_every_group_round_trips_through_netcdf(store: Path, tmp_path: Path, group: str):
    ds = open_group(store, group).load()
    path = tmp_path / "group.nc"
    ds.to_netcdf(path, engine="scipy")
    with xr.open_dataset(path, engine="scipy") as back:
        back = back.load()
    assert set(back.variables) == set(ds.variables)
    assert back.attrs == ds.attrs
    for name, var in ds.variables.items():
        assert back[name].dims == var.dims and back[name].attrs == var.attrs, name
        if var.dtype.kind in "fiu":
            np.testing.assert_array_equal(back[name].values, var.values, err_msg=name)
        else:
            assert list(back[name].values) == list(var.values), name


def test_the_checkpoint_is_not_in_the_data_tree(store: Path):
    assert has_checkpoint(store)
    for consolidated in (True, False):  # readers' default, and a walk of the folders
        tree = xr.open_datatree(store, engine="zarr", consolidated=consolidated)
        assert set(tree.groups) == {"/", *(f"/{g}" for g in GROUPS[1:])}, tree.groups
        names = {str(name) for node in tree.subtree for name in node.variables}
        assert not [n for n in names if n.startswith(("sim", "output", "fluid", "__meta__"))]


def test_a_scene_without_particles_opens_as_one_tree(tmp_path: Path):
    """Its particle arrays hold no particles but every frame, so the tree's groups agree."""
    out = tmp_path / "fluid.zarr"
    run(small_scene(particles=False), out)
    tree = xr.open_datatree(out, engine="zarr")
    n = tree.sizes["frame"]
    assert n > 3 and tree["particles"].sizes == {"frame": n, "particle": 0, "xyz": 3}
    assert set(tree["series"].data_vars) == {"pressure_gradient", "flow_rate", "kinetic_energy"}


def test_a_series_is_one_entry_of_the_registry(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """A new entry of engine/series.py SERIES is computed, stored with its units and long
    name, and plotted by name: nothing else changes."""
    entry = series.Series("domain_length", series.Meta("m", "the domain length along x"),
                          lambda sim, stats, s: sim.grid.lengths[0])
    monkeypatch.setattr(series, "SERIES", (*series.SERIES, entry))
    out = tmp_path / "extra.zarr"
    run(small_scene(particles=False), out)
    values = xr.open_zarr(out, group="series")["domain_length"]
    assert values.attrs == {"units": "m", "long_name": "the domain length along x"}
    assert np.allclose(values.values, 1.5e-3) and not math.isnan(values.values[-1])
