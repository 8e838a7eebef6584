"""Bad scenes are refused with one clear error naming the field and the value."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest

from mission.scenes import load_scene
from planner import SceneError, scene_from_dict, scene_to_dict
from planner.scene import decode_occupancy, encode_occupancy, occupancy_from_rows, occupancy_to_rows

GOOD = {
    "format": "vantage.scene/1", "resolution": 0.5, "occupancy": ["....", ".#..", "...."],
    "start": [0, 0], "connectivity": 8, "tether": {"max_length": 5.0},
}


def bad(**changes):
    data = json.loads(json.dumps(GOOD))
    for key, value in changes.items():
        if "__" in key:
            outer, inner = key.split("__")
            data[outer][inner] = value
        elif value is ...:
            data.pop(key)
        else:
            data[key] = value
    return data


CASES = [
    (bad(format="vantage.scene/2"), "format", "vantage.scene/2"),
    (bad(resolution=0), "resolution", "0"),
    (bad(resolution=-1.5), "resolution", "-1.5"),
    (bad(resolution="big"), "resolution", "big"),
    (bad(occupancy=["....", ".#.", "...."]), "occupancy", "lengths"),
    (bad(occupancy=["..x.", "....", "...."]), "occupancy[0]", "'x'"),
    (bad(occupancy=[[0, 1], [0, 2]]), "occupancy", "2"),
    (bad(start=[9, 0]), "start", "[9, 0]"),
    (bad(start=[1, 1]), "start", "blocked"),
    (bad(start=[0]), "start", "[0]"),
    (bad(connectivity=6), "connectivity", "6"),
    (bad(connectivity=5), "connectivity", "5"),
    (bad(gamma=1.5), "gamma", "1.5"),
    (bad(rewards=[[0, 0, 0, 0], [0, 0, 0, 0]]), "rewards", "[2, 4]"),
    (bad(rewards=[[0, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 0]]), "rewards", "-1"),
    (bad(rewards=[[0, 0, 0, 0], [0, float("nan"), 0, 0], [0, 0, 0, 0]]), "rewards", "nan"),
    (bad(tether__anchor=[1, 1]), "tether.anchor", "blocked"),
    (bad(tether__max_length=0), "tether.max_length", "0"),
    (bad(risk={"w_prox": -1}), "risk.w_prox", "-1"),
    (bad(risk={"combination": "neural"}), "risk.combination", "neural"),
    (bad(risk={"fuzzy_turns_hi": 0.5}), "risk.fuzzy_turns_hi", "fuzzy_turns_lo"),
    (bad(risk={"fuzzy_state_high": 2.0}), "risk.fuzzy_state_high", "2.0"),
    (bad(risk={"fuzzy_path_mid": 1.0}), "risk.fuzzy_path_mid", "1.0"),
    (bad(risk={"fuzzy_high": 6.0}), "risk.fuzzy_high", "6.0"),
    (bad(risk={"fuzzy_length_hi": -1}), "risk.fuzzy_length_hi", "-1"),
    (bad(risk={"d_safe": 0.1, "d_min": 0.2}), "risk.d_safe", "0.1"),
    (bad(risk={"wobble": 1}), "risk.wobble", "unknown"),
    (bad(colour="red"), "colour", "unknown"),
    (bad(poi={"position": [1.0]}), "poi.position", "[1.0]"),
    (bad(start=...), "start", "required"),
    (bad(geo={"latitude": 91.0, "longitude": 8.5, "altitude": 400.0}), "geo.latitude", "91.0"),
    (bad(geo={"latitude": -90.5, "longitude": 8.5, "altitude": 400.0}), "geo.latitude", "-90.5"),
    (bad(geo={"latitude": 47.0, "longitude": 180.25, "altitude": 400.0}), "geo.longitude", "180.25"),
    (bad(geo={"latitude": 47.0, "longitude": -200, "altitude": 400.0}), "geo.longitude", "-200"),
    (bad(geo={"latitude": 47.0, "longitude": 8.5, "altitude": float("inf")}), "geo.altitude", "inf"),
    (bad(geo={"latitude": 47.0, "longitude": 8.5, "altitude": float("nan")}), "geo.altitude", "nan"),
    (bad(geo={"latitude": 47.0, "longitude": 8.5, "altitude": "high"}), "geo.altitude", "high"),
    (bad(geo={"latitude": 47.0, "longitude": 8.5, "altitude": 1e6}), "geo.altitude", "1000000.0"),
    (bad(geo={"latitude": 47.0, "altitude": 400.0}), "geo.longitude", "required"),
    (bad(geo={"latitude": 47.0, "longitude": 8.5, "altitude": 1.0, "datum": "WGS-84"}), "geo.datum", "unknown"),
    (bad(geo=[47.0, 8.5, 400.0]), "geo", "[47.0, 8.5, 400.0]"),
]


@pytest.mark.parametrize("data,field,value", CASES, ids=[c[1] + ":" + c[2] for c in CASES])
def test_bad_field_is_named_with_its_value(data, field, value):
    with pytest.raises(SceneError) as info:
        scene_from_dict(data)
    assert info.value.field == field
    assert value in str(info.value)


def test_grid_over_the_cell_limit_is_refused_before_decoding():
    data = bad(occupancy=["." * 1000] * 1000)
    with pytest.raises(SceneError) as info:
        scene_from_dict(data, max_cells=10_000)
    assert info.value.field == "occupancy" and "10000" in str(info.value)


def test_3d_nested_lists_and_round_trip():
    data = bad(occupancy=[[[0, 0], [0, 1]], [[0, 0], [0, 0]]], start=[0, 0, 0], connectivity=26,
               tether={"max_length": 3.0}, poi={"position": [0.5, 0.5, 0.5]})
    scene = scene_from_dict(data)
    assert scene.shape == (2, 2, 2) and scene.blocked[0, 1, 1]
    again = scene_from_dict(scene_to_dict(scene))
    assert (again.blocked == scene.blocked).all() and again.start == scene.start
    assert again.tether == scene.tether and again.poi == scene.poi


def test_round_trip_2d_keeps_everything():
    scene = load_scene("demo-2d")
    again = scene_from_dict(scene_to_dict(scene))
    assert (again.blocked == scene.blocked).all()
    assert again.risk == scene.risk and again.tether == scene.tether and again.altitude == scene.altitude
    assert (again.viewpoint_quality == scene.viewpoint_quality).all()
    assert scene.geo is not None and again.geo == scene.geo


def test_geo_reference_is_optional_and_written_back_only_when_given():
    plain = scene_from_dict(bad())
    assert plain.geo is None and "geo" not in scene_to_dict(plain)
    placed = scene_from_dict(bad(geo={"latitude": -33.5, "longitude": 151, "altitude": -2}))
    assert scene_to_dict(placed)["geo"] == {"latitude": -33.5, "longitude": 151.0, "altitude": -2.0}


def test_occupancy_codec_round_trips_and_names_bad_rows():
    import numpy as np

    grid = np.random.default_rng(3).random((7, 5)) < 0.3
    rows = occupancy_to_rows(grid)
    assert len(rows) == 7 and {len(r) for r in rows} == {5}
    assert all(ch == ("#" if grid[i, j] else ".") for i, r in enumerate(rows) for j, ch in enumerate(r))
    assert (occupancy_from_rows(rows) == grid).all()
    cube = np.random.default_rng(4).random((2, 3, 2)) < 0.5
    assert encode_occupancy(grid) == rows and encode_occupancy(cube) == cube.astype(int).tolist()
    assert (decode_occupancy(encode_occupancy(cube)) == cube).all() and (decode_occupancy(rows) == grid).all()
    with pytest.raises(SceneError) as info:
        occupancy_from_rows(["..", ".x"])
    assert info.value.field == "occupancy[1]" and "'x'" in info.value.message
    with pytest.raises(SceneError) as info:
        occupancy_from_rows(["..", "..."])
    assert info.value.field == "occupancy" and "[2, 3]" in info.value.message
    with pytest.raises(ValueError):
        occupancy_to_rows(cube)


def test_world_cell_conversions_are_inverse():
    scene = scene_from_dict(bad(origin=[10.0, -3.0]))
    for cell in [(0, 0), (2, 3), (1, 0)]:
        assert scene.world_to_cell(scene.cell_to_world(cell)) == cell
    assert math.isclose(scene.cell_to_world((2, 3))[0], 11.0)


def run_cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "vantage", *args], capture_output=True, text=True,
                          timeout=120, cwd=cwd)


@pytest.mark.slow
@pytest.mark.parametrize("data,field,value", CASES[:6], ids=[c[1] for c in CASES[:6]])
def test_cli_bad_scene_exits_2_with_one_line(tmp_path, data, field, value):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    proc = run_cli("plan", str(path))
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and field in lines[0] and "Traceback" not in proc.stderr


@pytest.mark.slow
def test_cli_not_json_and_missing_file(tmp_path):
    path = tmp_path / "broken.json"
    path.write_text("{ not json")
    for ref in (str(path), "no-such-scene"):
        proc = run_cli("plan", ref)
        assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1
