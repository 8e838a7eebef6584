"""``vantage plan --export``: the QGroundControl plan, the MAVLink waypoint file and the picture."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from mission.export import check_exports, geo_mission, plan_svg, qgc_plan, waypoints_text, write_exports
from mission.scenes import load_scene
from planner import Problem, greedy_plan, plan_scene, scene_from_dict, scene_to_dict
from planner.errors import ExportError, SceneError
from planner.geo import enu_to_geodetic, geodetic_to_enu
from vantage.cli import main

SVG = "{http://www.w3.org/2000/svg}"


@pytest.fixture(scope="module", params=["demo-2d", pytest.param("demo-3d", marks=pytest.mark.slow)])
def planned(request):
    scene = load_scene(request.param)
    problem = Problem(scene)
    plan = plan_scene(scene, problem=problem, engine="python")  # the same plan as the compiled engine's
    return scene, problem, plan


def expected_points(scene, plan):
    """The plan's cells as (latitude, longitude, altitude above home), computed here from
    the cell indices: cell centre = origin + resolution x index; a 2-D plan at the scene's
    altitude; home = the start cell's centre on the ground (3-D: 0.45 cells above its floor)."""
    cells = np.asarray(plan.cells, dtype=np.float64)
    enu = scene.origin_array + scene.resolution * cells
    start = scene.origin_array + scene.resolution * np.asarray(scene.start, dtype=np.float64)
    if scene.ndim == 2:
        enu = np.column_stack([enu, np.full(len(enu), scene.altitude)])
        home = np.append(start, 0.0)
    else:
        home = start - [0, 0, 0.45 * scene.resolution]
    g = enu_to_geodetic(np.vstack([home, enu]), scene.geo)
    return g[0], g[1:]


def qgc_loads(doc: dict) -> list[tuple[float, float, float]]:
    """Read a .plan the way QGroundControl's loader does and refuse what it refuses
    (QGC MissionController::_loadJsonMissionFileV2, MissionItem::load,
    SimpleMissionItem::load): the keys, their JSON types and the counts it checks."""
    assert doc["fileType"] == "Plan" and doc["version"] == 1 and isinstance(doc["groundStation"], str)
    assert doc["geoFence"] == {"circles": [], "polygons": [], "version": 2}
    assert doc["rallyPoints"] == {"points": [], "version": 2}
    m = doc["mission"]
    assert m["version"] == 2 and m["firmwareType"] == 12 and m["vehicleType"] == 2
    for key in ("cruiseSpeed", "hoverSpeed", "globalPlanAltitudeMode"):
        assert isinstance(m[key], (int, float))
    home = m["plannedHomePosition"]
    assert isinstance(home, list) and len(home) == 3 and all(isinstance(v, float) for v in home)
    assert isinstance(m["items"], list) and m["items"]
    out = []
    for k, item in enumerate(m["items"]):
        assert item["type"] == "SimpleItem"
        assert isinstance(item["frame"], int) and isinstance(item["command"], int)
        assert isinstance(item["autoContinue"], bool) and item["doJumpId"] == k + 1
        params = item["params"]
        assert len(params) == 7 and all(p is None or isinstance(p, (int, float)) for p in params)
        # the altitude keys come together or not at all
        assert {"AltitudeMode", "Altitude", "AMSLAltAboveTerrain"} <= set(item)
        assert item["AltitudeMode"] == 1 and item["Altitude"] == params[6]
        assert item["command"] == 16 and item["frame"] == 3
        out.append((params[4], params[5], params[6]))
    return out


def test_waypoint_file_loads_with_pymavlink_and_matches_the_plan(planned, tmp_path):
    from pymavlink import mavwp

    scene, _, plan = planned
    path = tmp_path / "plan.waypoints"
    write_exports([path], scene, plan)
    assert path.read_text().splitlines()[0] == "QGC WPL 110"
    assert all(len(line.split("\t")) == 12 for line in path.read_text().splitlines()[1:])
    loader = mavwp.MAVWPLoader()
    assert loader.load(str(path)) == len(plan.cells) + 1
    home, points = expected_points(scene, plan)
    wp0 = loader.wp(0)
    assert (wp0.seq, wp0.frame, wp0.command, wp0.current) == (0, 0, 16, 1)
    assert abs(wp0.x - home[0]) < 1e-7 and abs(wp0.y - home[1]) < 1e-7 and abs(wp0.z - home[2]) < 1e-3
    for k, (lat, lon, h) in enumerate(points, start=1):
        w = loader.wp(k)
        assert (w.seq, w.frame, w.command, w.autocontinue) == (k, 3, 16, 1)
        assert abs(w.x - lat) < 1e-7 and abs(w.y - lon) < 1e-7, k
        assert abs(w.z - (h - home[2])) < 1e-3, k
    # and back to the map: the file's points are the plan's cell centres, to the millimetre
    absolute = [(loader.wp(k).x, loader.wp(k).y, loader.wp(k).z + wp0.z) for k in range(1, loader.count())]
    enu = geodetic_to_enu(np.array(absolute), scene.geo)
    centres = np.asarray(plan.points)
    assert np.abs(enu[:, :2] - centres[:, :2]).max() < 1e-3
    if scene.ndim == 2:
        assert np.abs(enu[:, 2] - scene.altitude).max() < 1e-3
        assert all(abs(loader.wp(k).z - scene.altitude) < 1e-3 for k in range(1, loader.count()))


def test_qgc_plan_parses_as_qgroundcontrols_format_and_matches_the_plan(planned, tmp_path):
    scene, _, plan = planned
    path = tmp_path / "plan.plan"
    write_exports([path], scene, plan)
    doc = json.loads(path.read_text())  # strict JSON: no NaN
    items = qgc_loads(doc)
    home, points = expected_points(scene, plan)
    assert len(items) == len(plan.cells)
    assert abs(doc["mission"]["plannedHomePosition"][0] - home[0]) < 1e-7
    assert abs(doc["mission"]["plannedHomePosition"][1] - home[1]) < 1e-7
    for (lat, lon, rel), (elat, elon, eh) in zip(items, points):
        assert abs(lat - elat) < 1e-7 and abs(lon - elon) < 1e-7 and abs(rel - (eh - home[2])) < 1e-3
    # the yaw looks at the POI from each waypoint: degrees clockwise from North
    poi = np.asarray(scene.poi.position)
    for item, p in zip(doc["mission"]["items"], plan.points):
        want = math.degrees(math.atan2(poi[0] - p[0], poi[1] - p[1])) % 360
        assert abs(item["params"][3] - want) < 0.01


def test_picture_parses_and_has_the_plans_polyline(planned, tmp_path):
    scene, problem, plan = planned
    greedy = greedy_plan(problem, engine="python")
    path = tmp_path / "plan.svg"
    write_exports([path], scene, plan, greedy=greedy, risk_model=problem.risk_model)
    root = ET.parse(path).getroot()
    assert root.tag == f"{SVG}svg"
    lines = {e.get("id"): e for e in root.iter(f"{SVG}polyline")}

    def points(ident):
        return [tuple(map(float, p.split(","))) for p in lines[ident].get("points").split()]

    route = points("plan-path")
    assert len(route) == len(plan.cells)
    # north up, east right: x grows with the cell's i, y falls with its j
    for (x0, y0), (x1, y1), a, b in zip(route, route[1:], plan.cells, plan.cells[1:]):
        assert np.sign(x1 - x0) == np.sign(b[0] - a[0]) and np.sign(y0 - y1) == np.sign(b[1] - a[1])
    assert len(points("greedy-path")) == len(greedy.cells)
    risk = points("risk-plot")
    assert len(risk) == len(plan.cells)
    heights = [y for _, y in risk]
    assert heights == sorted(heights, reverse=True) and heights[0] > heights[-1]  # risk only accumulates
    tether = points("tether")
    assert tether[-1] == route[-1]  # the tether at the viewpoint
    if tuple(scene.tether.anchor) == tuple(scene.start):
        assert tether[0] == route[0]
    text = " ".join(t.text or "" for t in root.iter(f"{SVG}text"))
    assert f"{plan.utility:.4f}" in text and "greedy" in text and "cumulative risk" in text


def test_cumulative_risk_is_the_incremental_evaluation_of_each_prefix(planned):
    scene, problem, plan = planned
    rm = problem.risk_model
    cumulative = rm.cumulative_risk(plan.cells)
    assert len(cumulative) == len(plan.cells) and cumulative[-1] == plan.risk
    for k in (1, len(plan.cells) // 2, len(plan.cells)):
        assert math.isclose(cumulative[k - 1], rm.evaluate(plan.cells[:k]).risk, rel_tol=1e-12)
    assert all(b >= a for a, b in zip(cumulative, cumulative[1:]))


def _without_geo(name="demo-2d"):
    data = scene_to_dict(load_scene(name))
    data.pop("geo")
    return scene_from_dict(data, name="nogeo")


def test_mission_files_need_the_geo_reference_the_picture_does_not(tmp_path):
    scene = _without_geo()
    plan = plan_scene(scene, engine="python")
    for name in ("a.plan", "a.waypoints"):
        with pytest.raises(SceneError) as info:
            write_exports([tmp_path / "a.svg", tmp_path / name], scene, plan)
        assert info.value.field == "geo"
        assert not list(tmp_path.iterdir())  # nothing written when one of the files cannot be
    write_exports([tmp_path / "a.svg"], scene, plan)
    assert ET.parse(tmp_path / "a.svg").getroot().tag == f"{SVG}svg"
    with pytest.raises(ExportError, match="'.png'"):
        check_exports(["x.png"], scene)


def test_mission_without_poi_has_no_yaw(tmp_path):
    data = scene_to_dict(load_scene("demo-2d"))
    q = load_scene("demo-2d").viewpoint_quality
    data.pop("poi")
    data["rewards"] = q.tolist()
    scene = scene_from_dict(data)
    plan = plan_scene(scene)
    mission = geo_mission(scene, plan)
    assert all(math.isnan(w.yaw) for w in mission.waypoints)
    doc = qgc_plan(mission)
    assert all(item["params"][3] is None for item in doc["mission"]["items"])
    assert json.loads(json.dumps(doc, allow_nan=False)) == doc
    lines = waypoints_text(mission).splitlines()  # the header, home, then the waypoints
    assert all(line.split("\t")[7] == "nan" for line in lines[2:])
    assert plan_svg(scene, plan).count("<polyline") >= 2  # the plan and the risk plot


def test_cli_exports_every_format(tmp_path, capsys):
    files = [tmp_path / "p.plan", tmp_path / "p.waypoints", tmp_path / "p.svg"]
    args = ["plan", "demo-2d", "--json"] + [a for f in files for a in ("--export", str(f))]
    assert main(args) == 0
    out, err = capsys.readouterr()
    assert json.loads(out)["path"][0] == [3, 2]  # stdout stays one JSON object
    assert all(f.is_file() and f"wrote {f}" in err for f in files)
    mask = os.umask(0)
    os.umask(mask)
    assert all(f.stat().st_mode & 0o777 == 0o666 & ~mask for f in files)  # ordinary files, not private


@pytest.mark.slow
def test_cli_refuses_unknown_format_and_missing_geo_with_one_line(tmp_path):
    scene = tmp_path / "nogeo.json"
    scene.write_text(json.dumps(scene_to_dict(_without_geo())))
    for args, field in ((["--export", str(tmp_path / "x.png")], "'.png'"),
                        (["--export", str(tmp_path / "x.svg"), "--export", str(tmp_path / "x.waypoints")], "geo")):
        proc = subprocess.run([sys.executable, "-m", "vantage", "plan", str(scene), *args], capture_output=True,
                              text=True, timeout=300)
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == 2 and len(lines) == 1 and field in lines[0], proc.stderr
    assert not list(tmp_path.glob("x.*"))
    proc = subprocess.run([sys.executable, "-m", "vantage", "plan", str(scene), "--export", str(tmp_path / "x.svg")],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and (tmp_path / "x.svg").is_file(), proc.stderr


def test_unwritable_file_is_one_error(tmp_path):
    scene = load_scene("demo-2d")
    plan = plan_scene(scene)
    with pytest.raises(ExportError, match="cannot write"):
        write_exports([tmp_path / "missing-folder" / "p.plan"], scene, plan)


def test_help_names_every_export_format(capsys):
    from mission.export import FORMATS

    with pytest.raises(SystemExit):
        main(["plan", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert all(ext in text for ext in FORMATS)
