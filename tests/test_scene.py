"""Scene files: bundled scenes, the generator, and validation errors that name the field."""

from __future__ import annotations

import copy
import json

import pytest

from disastervc.common.sim import SceneError, bundled_scene_names, load_scene
from disastervc.common.sim.generate import CitySpec, generate_city
from disastervc.common.sim.scene import scene_from_dict

VALID = {
    "format": "disastervc-scene/1",
    "name": "example",
    "workzone_m": [1000, 1000, 200],
    "obstacles": [{"min_m": [100, 100, 0], "max_m": [160, 150, 80]}],
    "pois": [{"position_m": [120, 160, 40], "data_mbit": 10.0}],
    "uv_start_m": [[500, 500, 100], [500, 500, 100]],
    "params": {"T": 400, "snr0_db": 15.0},
}


def test_the_contract_example_loads():
    scene = scene_from_dict(copy.deepcopy(VALID))
    assert scene.n_pois == 1 and scene.n_uvs == 2 and scene.n_obstacles == 1
    assert scene.sim_params().T == 400


def test_bundled_scenes_load_by_name():
    assert {"city-earthquake", "tiny", "small-city"} <= set(bundled_scene_names())
    small = load_scene("small-city")
    assert (small.n_pois, small.n_uvs, small.sim_params().T) == (20, 2, 60)
    city = load_scene("city-earthquake")
    assert city.n_pois == 250 and city.n_uvs == 2
    assert city.workzone_m.tolist() == [1000, 1000, 200]
    assert set(city.obstacle_kinds) == {"building", "collapsed", "ruin"}
    # PoIs at different altitudes: on the ground and up building walls
    assert city.poi_position_m[:, 2].min() < 2.0 < 40.0 < city.poi_position_m[:, 2].max()


def test_a_scene_file_round_trips(tmp_path):
    path = tmp_path / "city.json"
    load_scene("city-earthquake").save(path)
    again = load_scene(str(path))
    assert again.to_dict() == load_scene("city-earthquake").to_dict()


@pytest.mark.parametrize("pois", [175, 325, 475])
def test_generator_is_reproducible_and_valid(pois):
    first = generate_city(CitySpec(n_pois=pois, n_uvs=3, seed=5))
    second = generate_city(CitySpec(n_pois=pois, n_uvs=3, seed=5))
    other = generate_city(CitySpec(n_pois=pois, n_uvs=3, seed=6))
    assert first.to_dict() == second.to_dict()
    assert first.to_dict() != other.to_dict()
    assert first.n_pois == pois and first.n_uvs == 3
    scene_from_dict(first.to_dict())  # the generator's output passes the loader's checks


def broken(path, value):
    raw = copy.deepcopy(VALID)
    target = raw
    for key in path[:-1]:
        target = target[key]
    if value is KeyError:
        del target[path[-1]]
    else:
        target[path[-1]] = value
    return raw


@pytest.mark.parametrize(("path", "value", "message"), [
    (("pois", 0, "position_m"), [130, 120, 40], r"pois\[0\]\.position_m: .* inside obstacles\[0\]"),
    (("pois", 0, "position_m"), [1200, 120, 40], r"pois\[0\]\.position_m: .* outside the workzone"),
    (("pois", 0, "data_mbit"), -1.0, r"pois\[0\]\.data_mbit: must be positive"),
    (("obstacles", 0, "max_m"), [90, 150, 80], r"obstacles\[0\]: inverted"),
    (("params", "snr_threshold"), 3, r"unknown parameter 'snr_threshold'"),
    (("params", "T"), 0, r"params\.T must be at least 1"),
    (("params", "n_polar"), 10**6, r"= 40,000,000 moves per UV; at most 20,000"),
    (("workzone_m",), [1e7, 1e7, 200], r"workzone_m: .* observation cubes of 20 m; at most 4,000,000"),
    (("params", "service_radius_m"), -5.0, r"params\.service_radius_m must be a finite number of metres >= 0"),
    (("params", "service_radius_m"), float("inf"), r"params\.service_radius_m must be a finite number"),
    (("params", "service_radius_m"), float("nan"), r"params\.service_radius_m must be a finite number"),
    (("params", "service_radius_m"), "far", r"params\.service_radius_m: expected float, got str 'far'"),
    (("params", "service_radius_m"), True, r"params\.service_radius_m: expected float, got a boolean"),
    (("format",), "disastervc-scene/2", r"format: expected 'disastervc-scene/1'"),
    (("uv_start_m", 1), [130, 120, 40], r"uv_start_m\[1\]: .* inside obstacles\[0\]"),
    (("workzone_m",), [1000, 1000], r"workzone_m: expected \[x, y, z\]"),
    (("pois",), KeyError, r"pois: missing"),
])
def test_validation_names_the_offending_field(path, value, message):
    with pytest.raises(SceneError, match=message):
        scene_from_dict(broken(path, value), source="scene.json")


@pytest.mark.parametrize(("radius", "resolved"), [(None, 55.2586), (80, 80.0), (0.0, 0.0)])
def test_the_service_radius_is_optional_and_resolves(radius, resolved):
    scene = scene_from_dict(broken(("params", "service_radius_m"), radius), source="scene.json")
    assert scene.sim_params().resolved_service_radius_m == pytest.approx(resolved, abs=1e-4)
    assert scene.sim_params().resolved_dict()["service_radius_m"] == pytest.approx(resolved, abs=1e-4)
    assert scene_from_dict(scene.to_dict()).params == scene.params  # null round-trips through a file


def test_a_deeply_nested_scene_file_is_a_scene_error(tmp_path):
    path = tmp_path / "deep.json"
    path.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(SceneError, match="nested too deeply to be a scene"):
        load_scene(str(path))


def test_a_missing_file_or_bad_json_is_a_scene_error(tmp_path):
    with pytest.raises(SceneError, match="no such file, and not a bundled scene"):
        load_scene(str(tmp_path / "nope.json"))
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(VALID)[:-5])
    with pytest.raises(SceneError, match="not valid JSON"):
        load_scene(str(bad))
