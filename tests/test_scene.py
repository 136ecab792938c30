"""The scene model: every repository and contract scene validates; every rule names the offending
key."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest
from pydantic import ValidationError

from pipebed.cli import main
from pipebed.engine.scene import PRESETS, Scene, apply_overrides, format_errors, set_values

PIPE = {
    "fluid": {"density": 1000.0, "kinematic_viscosity": 1e-6},
    "domain": {"kind": "pipe", "diameter": 5e-3, "length": 2e-2},
    "flow": {"bulk_velocity": 0.1839},
    "species": [{"name": "large", "diameter": 1e-3, "density": 2500.0, "volume_fraction": 0.15}],
    "numerics": {"cells_per_diameter": 6},
    "run": {"steps": 10},
}
BOX = {
    "fluid": {"density": 1000.0, "kinematic_viscosity": 1e-6},
    "domain": {"kind": "box", "size": [1e-2, 1e-2, 1e-2], "walls": ["z-", "z+"]},
    "species": [{"name": "a", "diameter": 1e-3, "density": 2500.0}],
    "particles": [{"species": "a", "position": [5e-3, 5e-3, 5e-3]}],
    "numerics": {"cells_per_diameter": 6},
    "run": {"steps": 10},
}


def errors_of(data: dict) -> list[str]:
    with pytest.raises(ValidationError) as info:
        Scene.model_validate(data)
    return format_errors(info.value)


def with_change(base: dict, path: str, value) -> dict:
    return set_values(base, {path: value})


CONTRACT_SCENES = ["bounce_st27", "case1", "case2", "case3", "poiseuille", "stokes_array"]


def test_repository_scenes_validate(scenes_dir):
    """The repository's scenes: the contract's, and the first-run scene, small enough for a
    minute on the reference machine."""
    names = sorted(p.stem for p in scenes_dir.glob("*.toml"))
    assert names == sorted([*CONTRACT_SCENES, "first"])
    for path in scenes_dir.glob("*.toml"):
        scene = Scene.from_file(path)
        assert scene.derived().n_steps > 0
    first = Scene.from_file(scenes_dir / "first.toml").derived()
    assert first.estimated_wall_s < 60 and first.n_particles > 0
    assert set(first.counts_random) == {"large", "small"}


def test_contract_scenes_pass_the_check_command(shared_scenes_dir, capsys):
    """The contract's scenes (../shared/scenes): each parses and `pipebed check` accepts it."""
    names = sorted(p.stem for p in shared_scenes_dir.glob("*.toml"))
    assert names == CONTRACT_SCENES
    for name in names:
        assert main(["check", str(shared_scenes_dir / f"{name}.toml")]) == 0
        assert capsys.readouterr().out.split()[:2] == ["scene", name]


def test_repository_scenes_are_the_contract(scenes_dir, shared_scenes_dir):
    """The copies in scenes/ are the contract's files, byte for byte."""
    for path in sorted(shared_scenes_dir.glob("*.toml")):
        assert (scenes_dir / path.name).read_bytes() == path.read_bytes(), path.name


def test_case_derived_numbers(scenes_dir):
    d = Scene.from_file(scenes_dir / "case3.toml").derived()
    assert d.grid == (320, 96, 96)
    assert d.dx == pytest.approx(6.25e-5)
    assert d.reynolds_bulk == pytest.approx(919.5, rel=1e-3)
    assert d.shields["large"] == pytest.approx(0.02, rel=2e-3)
    assert d.shields["small"] == pytest.approx(0.04, rel=2e-3)
    assert d.counts_random == {"large": 112, "small": 240}
    assert d.cfl == pytest.approx(0.48, rel=1e-2)
    d2 = Scene.from_file(scenes_dir / "case2.toml").derived()
    assert d2.shields["large"] == pytest.approx(0.04, rel=2e-3)
    assert d.markers == {"large": 746, "small": 173}  # ceil(pi (d/dx - 0.6)^2)


def test_unknown_key_is_named():
    data = with_change(PIPE, "numerics.cell_per_diameter", 8)
    assert any(e.startswith("numerics.cell_per_diameter:") for e in errors_of(data))
    data = with_change(PIPE, "species.0.colour", "red")
    assert any(e.startswith("species.0.colour:") for e in errors_of(data))


@pytest.mark.parametrize("path,value", [
    ("fluid.kinematic_viscosity", 0.0),
    ("fluid.kinematic_viscosity", -1e-6),
    ("fluid.density", 0.0),
    ("species.0.diameter", -1e-3),
    ("species.0.density", 0.0),
    ("domain.diameter", 0.0),
])
def test_non_physical_values(path, value):
    assert any(e.startswith(path + ":") for e in errors_of(with_change(PIPE, path, value)))


def test_particle_larger_than_pipe_or_box():
    assert any(e.startswith("species.0.diameter:") and "does not fit" in e
               for e in errors_of(with_change(PIPE, "species.0.diameter", 6e-3)))
    assert any(e.startswith("species.0.diameter:")
               for e in errors_of(with_change(BOX, "species.0.diameter", 2e-2)))


def test_volume_fraction_limits():
    errs = errors_of(with_change(PIPE, "species.0.volume_fraction", 0.7))
    assert any(e.startswith("species:") and "random close packing" in e for e in errs)
    errs = errors_of(with_change(PIPE, "species.0.volume_fraction", 0.45))
    assert any(e.startswith("species:") and "too high to place" in e for e in errs)


def test_hand_placed_particles():
    inside_wall = with_change(BOX, "particles.0.position", [5e-3, 5e-3, 2e-4])
    assert any(e.startswith("particles.0.position:") and "wall" in e
               for e in errors_of(inside_wall))
    outside = with_change(BOX, "particles.0.position", [5e-3, 1.2e-2, 5e-3])
    assert any(e.startswith("particles.0.position:") for e in errors_of(outside))
    two = json.loads(json.dumps(BOX))
    two["particles"].append({"species": "a", "position": [5.5e-3, 5e-3, 5e-3]})
    assert any(e.startswith("particles.1.position:") and "overlaps particle 0" in e
               for e in errors_of(two))
    unknown = with_change(BOX, "particles.0.species", "b")
    assert any(e.startswith("particles.0.species:") for e in errors_of(unknown))
    pipe = json.loads(json.dumps(PIPE))
    pipe["particles"] = [{"species": "large", "position": [1e-2, 3e-3, 0.6e-3]}]
    assert any(e.startswith("particles.0.position:") for e in errors_of(pipe))


def test_time_step_beyond_stability_limits():
    errs = errors_of(with_change(PIPE, "numerics.dt", 1e-3))
    assert any(e.startswith("numerics.dt:") and "advective" in e and "CFL" in e for e in errs)
    viscous = with_change(with_change(PIPE, "fluid.kinematic_viscosity", 1e-3), "numerics.dt", 1e-4)
    errs = errors_of(viscous)
    assert any(e.startswith("numerics.dt:") and "viscous" in e for e in errs)
    cfl = with_change(PIPE, "numerics.cfl", 2.0)
    assert any(e.startswith("numerics.cfl:") for e in errors_of(cfl))


def test_contact_time_bounds_the_time_step(scenes_dir):
    """The contact lasts N dt (21): the adapted dt keeps an impact at the settling speed below
    0.1 d of overlap, delta = u N dt / pi; a fixed dt that would pass 0.25 d is refused."""
    coarse = ['numerics.cfl=0.8', 'numerics.cells_per_diameter=8']  # the viscous limit is far
    bounce = Scene.from_file(scenes_dir / "bounce_st27.toml", coarse)
    d = bounce.derived()
    u, n, diameter = d.velocity_scale, bounce.collisions.stretch_steps, 6e-3
    assert d.dt == pytest.approx(d.dt_contact_limit) and "overlap below 0.1 d" in d.dt_mode
    assert u * n * d.dt / (math.pi * diameter) == pytest.approx(0.1)
    dry = Scene.from_file(scenes_dir / "bounce_st27.toml",
                          coarse + ["collisions.enabled=false"])
    assert dry.derived().dt > 1.4 * d.dt  # the viscous limit, 6.7e-4 s
    refused = with_change(with_change(PIPE, "numerics.cells_per_diameter", 4),
                          "numerics.dt", 9e-4)
    assert any(e.startswith("numerics.dt:") and "overlap" in e and "stretch_steps" in e
               for e in errors_of(refused))


def test_other_cross_field_rules():
    assert any(e.startswith("run:") for e in errors_of(with_change(PIPE, "run", {})))
    both = with_change(PIPE, "numerics.dx", 1e-4)
    assert any(e.startswith("numerics.dx:") for e in errors_of(both))
    flow_x_walls = with_change(with_change(BOX, "domain.walls", ["x-", "x+"]), "flow",
                               {"bulk_velocity": 0.1})
    assert any(e.startswith("flow.bulk_velocity:") for e in errors_of(flow_x_walls))
    narrow = with_change(PIPE, "domain.box_width", 4e-3)
    assert any(e.startswith("domain.box_width:") for e in errors_of(narrow))
    short = with_change(with_change(BOX, "domain.size", [2e-3, 1e-2, 1e-2]), "particles",
                        [{"species": "a", "position": [1e-3, 3e-3, 5e-3]},
                         {"species": "a", "position": [1e-3, 6e-3, 5e-3]}])
    assert any(e.startswith("domain.size:") and "contact search distance" in e
               for e in errors_of(short))
    one_wall = with_change(BOX, "domain.walls", ["z-"])
    assert any(e.startswith("domain.walls:") for e in errors_of(one_wall))
    count = with_change(PIPE, "species.0.count", 10)
    assert any(e.startswith("species.0.count:") for e in errors_of(count))


def test_presets_and_explicit_override():
    draft = Scene.model_validate(with_change(PIPE, "numerics", {"fidelity": "draft"})).derived()
    assert draft.cells_per_diameter == pytest.approx(PRESETS["draft"].cells_per_diameter, 0.05)
    assert draft.particle_substeps == PRESETS["draft"].particle_substeps
    mixed = Scene.model_validate(with_change(PIPE, "numerics",
                                             {"fidelity": "draft", "particle_substeps": 7}))
    assert mixed.derived().particle_substeps == 7


def test_overrides_parse_toml_values():
    out = apply_overrides(PIPE, ["numerics.cells_per_diameter=8", "run.steps=200",
                                 "name=\"x\"", "gravity=[0, -9.81, 0]", "species.0.density=3000"])
    assert out["numerics"]["cells_per_diameter"] == 8
    assert out["gravity"] == [0, -9.81, 0]
    assert out["species"][0]["density"] == 3000
    with pytest.raises(ValueError):
        apply_overrides(PIPE, ["novalue"])


def test_check_command(scenes_dir, tmp_path):
    ok = subprocess.run([sys.executable, "-m", "pipebed.cli", "check",
                         str(scenes_dir / "case1.toml"), "--set", "numerics.cells_per_diameter=8"],
                        capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr
    assert "Shields (large)" in ok.stdout and "160 x 48 x 48" in ok.stdout
    bad = subprocess.run([sys.executable, "-m", "pipebed.cli", "check",
                          str(scenes_dir / "case1.toml"), "--set", "numerics.dt=1e-2"],
                         capture_output=True, text=True)
    assert bad.returncode != 0 and "numerics.dt:" in bad.stderr


@pytest.mark.parametrize("lubrication", [True, False])
@pytest.mark.parametrize("cells", [4, 8, 16])
def test_shortest_periodic_length_is_what_the_contact_search_needs(cells: int,
                                                                   lubrication: bool) -> None:
    """The scene refuses a periodic length below twice the contact search distance (with the
    lubrication reach of (17'), 3 h_dx) and accepts one just above, which the contact solver then
    takes: the rule said 2.25 diameters while the search needed 2.64 at 4 cells per diameter, so
    a scene passed its check and failed in its first step with an engine error."""
    from pipebed.engine.simulation import Simulation

    d = 5e-4

    def periodic(length: float) -> dict:
        return {"name": "short", "fluid": {"density": 1000.0, "kinematic_viscosity": 1e-6},
                "domain": {"kind": "periodic", "size": [length, 3 * d, 3 * d]},
                "species": [{"name": "a", "diameter": d, "density": 2500.0}],
                "particles": [{"species": "a", "position": [0.25 * length, 1.5 * d, 1.5 * d]},
                              {"species": "a", "position": [0.75 * length, 1.5 * d, 1.2 * d]}],
                "collisions": {"lubrication": lubrication},
                "numerics": {"dx": d / cells, "dt": 1e-5, "particle_substeps": 2},
                "run": {"steps": 1}}

    def refused_length(length: float) -> bool:
        try:
            Scene.model_validate(periodic(length))
        except ValidationError as exc:
            return any(e.startswith("domain.size:") for e in format_errors(exc))
        return False

    lengths = [n * d / cells for n in range(2 * cells, 4 * cells)]
    refused = [x for x in lengths if refused_length(x)]
    accepted = [x for x in lengths if x not in refused]
    assert refused and accepted and max(refused) < min(accepted)
    Simulation(Scene.model_validate(periodic(min(accepted)))).step()
