"""A plan as files other tools open: a QGroundControl plan (``.plan``), a MAVLink
waypoint file (``.waypoints``, QGC WPL 110) and a picture for a report (``.svg``).

The two mission files need the scene's geo-reference (``geo``: the WGS-84 position of
the map's ENU origin, :class:`planner.geo.GeoReference`); the picture does not. Every
waypoint is a plan cell, in order, the first above the start: its latitude and
longitude are the cell centre's (converted exactly, :func:`planner.geo.enu_to_geodetic`),
its altitude is relative to home, the start cell on the ground (a 2-D plan flies at the
scene's ``altitude``, a 3-D one at its cells' heights), as ``vantage fly`` flies it
(:func:`vehicle.frames.scene_home_enu`, :func:`vehicle.frames.scene_path_enu`). The
mission ends at the viewpoint: the way back along the flown path, which a tethered
vehicle needs to unwind its contact points, is not in it. docs/export.md has the formats.

The picture is written by hand as plain SVG: the map (obstacles, reward as colour, in the
console's colours, :data:`mission.render.REWARD_COLOURS` and
:data:`mission.render.MARK_COLOURS`), the plan, the greedy path, the POI, the tether
with its anchor and contact points, a legend, and the cumulative risk along the path.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from dataclasses import dataclass
from html import escape  # xml.sax.saxutils' escape imports urllib and http (50 ms)
from pathlib import Path

import numpy as np

from planner.errors import ExportError, SceneError
from planner.geo import enu_to_geodetic
from planner.risk import RiskModel
from planner.tether import TetherModel
from vehicle.frames import scene_home_enu, scene_path_enu

from .render import MARK_COLOURS, REWARD_COLOURS, reward_shades

__all__ = [
    "FORMATS",
    "GEO_FORMATS",
    "DEFAULT_SPEED",
    "Waypoint",
    "GeoMission",
    "export_format",
    "check_exports",
    "geo_mission",
    "qgc_plan",
    "waypoints_text",
    "plan_svg",
    "write_exports",
]

#: The formats ``vantage plan --export FILE`` writes, by file extension.
FORMATS = {
    ".plan": "QGroundControl plan (JSON)",
    ".waypoints": "MAVLink waypoint file (QGC WPL 110)",
    ".svg": "picture: map, plan, greedy path, tether, risk along the path",
}
#: The formats that need the scene's geo-reference.
GEO_FORMATS = (".plan", ".waypoints")
#: Cruise and hover speed written into a ``.plan``, m/s: the service's default speed limit
#: along a plan (``vehicle.speed``).
DEFAULT_SPEED = 0.5

# MAVLink numbers (common.xml): what the files hold.
MAV_CMD_NAV_WAYPOINT = 16
MAV_FRAME_GLOBAL = 0
MAV_FRAME_GLOBAL_RELATIVE_ALT = 3
MAV_AUTOPILOT_PX4 = 12
MAV_TYPE_QUADROTOR = 2
#: QGroundControl's AltitudeMode "relative to home" (QGroundControlQmlGlobal::AltitudeModeRelative).
QGC_ALTITUDE_RELATIVE = 1


@dataclass(frozen=True)
class Waypoint:
    """One mission waypoint.

    Attributes
    ----------
    latitude, longitude : float
        Degrees (WGS-84).
    altitude : float
        Metres above home.
    hold : float
        Seconds to wait at the waypoint.
    acceptance : float
        Acceptance radius, metres.
    yaw : float
        Heading at the waypoint, degrees clockwise from North, towards the POI; NaN when
        there is none (the autopilot keeps its own heading mode).
    """

    latitude: float
    longitude: float
    altitude: float
    hold: float
    acceptance: float
    yaw: float


@dataclass(frozen=True)
class GeoMission:
    """A plan on the Earth: ``home`` is ``(latitude, longitude, altitude)`` (degrees,
    degrees, metres in the geo-reference's datum), ``waypoints`` one per plan cell."""

    home: tuple[float, float, float]
    waypoints: tuple[Waypoint, ...]


def export_format(path) -> str:
    """The format of an export file from its extension (``.plan``, ``.waypoints``,
    ``.svg``; case does not matter).

    Raises
    ------
    ExportError
        Naming the file and the formats known.
    """
    suffix = Path(path).suffix.lower()
    if suffix not in FORMATS:
        known = ", ".join(FORMATS)
        raise ExportError(f"{path}: unknown export format {suffix or '(no extension)'!r}; known: {known}")
    return suffix


def _require_geo(scene, what: str) -> None:
    if scene.geo is None:
        raise SceneError("geo", f"is required to export {what}: add the WGS-84 latitude, longitude and altitude "
                         "of the map's ENU origin to the scene (docs/scene-format.md)")


def _yaw_towards(point, poi) -> float:
    """Degrees clockwise from North from ``point`` to ``poi`` (map ENU); NaN when there
    is no POI or it is straight above or below."""
    if poi is None:
        return math.nan
    east, north = float(poi[0] - point[0]), float(poi[1] - point[1])
    if math.hypot(east, north) < 1e-6:
        return math.nan
    return math.degrees(math.atan2(east, north)) % 360.0


def geo_mission(scene, plan, *, hold: float = 0.0, acceptance: float | None = None) -> GeoMission:
    """The plan's waypoints in geodetic coordinates.

    Parameters
    ----------
    scene : planner.Scene
        With a ``geo`` reference.
    plan : planner.Plan
    hold : float
        Seconds to wait at each waypoint.
    acceptance : float, optional
        Acceptance radius, metres; default as ``vantage fly``: 0.3 cells, at most 0.1 m.

    Raises
    ------
    SceneError
        ``geo`` when the scene has no geo-reference.
    """
    _require_geo(scene, "a mission file")
    radius = acceptance if acceptance is not None else min(0.1, 0.3 * scene.resolution)
    home_enu = np.asarray(scene_home_enu(scene), dtype=np.float64)
    path = scene_path_enu(plan.points, scene)
    geodetic = enu_to_geodetic(np.vstack([home_enu, path]), scene.geo)
    home = tuple(float(v) for v in geodetic[0])
    poi = None
    if scene.poi is not None:
        poi = np.asarray(scene.poi.position, dtype=np.float64)
    # Rounded to 1e-10 degrees (about 10 micrometres) and 0.1 mm: far below anything a
    # vehicle resolves, and the files read 1.5 m rather than the float noise of 1.4999999990686774.
    waypoints = tuple(
        Waypoint(round(float(g[0]), 10), round(float(g[1]), 10), round(float(g[2] - home[2]), 4), float(hold),
                 round(float(radius), 4), round(_yaw_towards(p, poi), 2))
        for g, p in zip(geodetic[1:], path)
    )
    home = (round(home[0], 10), round(home[1], 10), round(home[2], 4))
    return GeoMission(home, waypoints)


def _json_number(v: float):
    return None if not math.isfinite(v) else float(v)


def qgc_plan(mission: GeoMission, *, speed: float = DEFAULT_SPEED) -> dict:
    """A QGroundControl plan file (``fileType`` "Plan", version 1) of a mission, for a
    PX4 multirotor: one ``SimpleItem`` NAV_WAYPOINT per waypoint, altitudes relative to
    home (frame GLOBAL_RELATIVE_ALT), no geofence and no rally points. QGroundControl
    writes NaN (the yaw when there is no POI) as ``null``."""
    items = []
    for k, w in enumerate(mission.waypoints):
        items.append({
            "AMSLAltAboveTerrain": None,
            "Altitude": w.altitude,
            "AltitudeMode": QGC_ALTITUDE_RELATIVE,
            "autoContinue": True,
            "command": MAV_CMD_NAV_WAYPOINT,
            "doJumpId": k + 1,
            "frame": MAV_FRAME_GLOBAL_RELATIVE_ALT,
            "params": [w.hold, w.acceptance, 0, _json_number(w.yaw), w.latitude, w.longitude, w.altitude],
            "type": "SimpleItem",
        })
    return {
        "fileType": "Plan",
        "geoFence": {"circles": [], "polygons": [], "version": 2},
        "groundStation": "QGroundControl",
        "mission": {
            "cruiseSpeed": float(speed),
            "firmwareType": MAV_AUTOPILOT_PX4,
            "globalPlanAltitudeMode": QGC_ALTITUDE_RELATIVE,
            "hoverSpeed": float(speed),
            "items": items,
            "plannedHomePosition": list(mission.home),
            "vehicleType": MAV_TYPE_QUADROTOR,
            "version": 2,
        },
        "rallyPoints": {"points": [], "version": 2},
        "version": 1,
    }


def _num(v: float) -> str:
    """A number for the text format: the shortest text that reads back as the same float."""
    return "nan" if math.isnan(v) else repr(float(v))


def waypoints_text(mission: GeoMission) -> str:
    """The mission as a QGC WPL 110 file: a header line, then one tab-separated line per
    item (seq, current, frame, command, param1..4, latitude, longitude, altitude,
    autocontinue); item 0 is home (absolute altitude), the rest the waypoints."""
    lines = ["QGC WPL 110"]
    lat, lon, alt = mission.home
    rows = [(0, 1, MAV_FRAME_GLOBAL, MAV_CMD_NAV_WAYPOINT, 0.0, 0.0, 0.0, 0.0, lat, lon, alt)]
    for k, w in enumerate(mission.waypoints, start=1):
        rows.append((k, 0, MAV_FRAME_GLOBAL_RELATIVE_ALT, MAV_CMD_NAV_WAYPOINT, w.hold, w.acceptance, 0.0, w.yaw,
                     w.latitude, w.longitude, w.altitude))
    for seq, current, frame, command, *numbers in rows:
        lines.append("\t".join([str(seq), str(current), str(frame), str(command), *map(_num, numbers), "1"]))
    return "\n".join(lines) + "\n"


# -- the picture -------------------------------------------------------------------------

_BACKGROUND = "#15191d"
_TEXT = "#d8dde3"
_DIM = "#8a939c"
_FONT = "font-family=\"DejaVu Sans, Helvetica, Arial, sans-serif\""


def _f(v: float) -> str:
    return f"{v:.2f}".rstrip("0").rstrip(".")


def _nice(x: float) -> float:
    """The largest of 1, 2, 5 x 10^k not above ``x`` (a scale bar's length)."""
    if x <= 0:
        return 1.0
    k = math.floor(math.log10(x))
    for m in (5, 2, 1):
        if m * 10 ** k <= x:
            return m * 10 ** k
    return 10 ** k


class _Svg:
    def __init__(self):
        self.parts: list[str] = []

    def add(self, text: str) -> None:
        self.parts.append(text)

    def text(self, x, y, s, *, size=12, fill=_TEXT, anchor="start", weight="normal") -> None:
        self.add(f'<text x="{_f(x)}" y="{_f(y)}" font-size="{size}" fill="{fill}" text-anchor="{anchor}" '
                 f'font-weight="{weight}">{escape(str(s))}</text>')

    @staticmethod
    def points(xy) -> str:
        return " ".join(f"{_f(x)},{_f(y)}" for x, y in xy)


def _tether_at_goal(scene, plan):
    """The anchor, the contact points and the goal of the tether at the plan's end (cell
    coordinates; a contact in 2-D is an obstacle corner, at half-integers), or None without
    a tether."""
    if scene.tether is None:
        return None
    replay = TetherModel.for_scene(scene).replay(plan.cells, scene.tether.contacts)
    return [tuple(scene.tether.anchor), *(tuple(float(v) for v in p) for p in replay.contact_points),
            tuple(plan.cells[-1])]


def plan_svg(scene, plan, *, greedy=None, risk_model: RiskModel | None = None,
             greedy_label: str | None = None) -> str:
    """The picture of a plan as SVG text.

    A 3-D scene is drawn top-down at the layer of the plan's goal (the path is drawn
    through every layer). The plan is the polyline ``id="plan-path"`` with one point per
    plan cell; the greedy path (``id="greedy-path"``), the tether at the viewpoint
    (``id="tether"``) and the cumulative risk per waypoint (``id="risk-plot"``, one point
    per plan cell, from :meth:`planner.risk.RiskModel.cumulative_risk`) likewise.
    ``greedy_label`` names another path drawn in the greedy path's place (docs/paper.md
    compares a plan with a second path that way); default: the greedy path's own label.
    """
    rm = risk_model or RiskModel(scene)
    nx, ny = scene.shape[0], scene.shape[1]
    layer = int(plan.cells[-1][2]) if scene.ndim == 3 else None
    blocked = scene.blocked if layer is None else scene.blocked[:, :, layer]
    quality = scene.viewpoint_quality if layer is None else scene.viewpoint_quality[:, :, layer]
    shade = np.where(blocked, -1, reward_shades(quality))

    px = min(40.0, max(1.0, 480.0 / max(nx, ny)))  # pixels per cell
    map_w, map_h = nx * px, ny * px
    margin, title_h, gap = 20.0, 44.0, 36.0
    plot_w, plot_h = max(map_w, 470.0), 190.0  # at least the width of the plot's title
    legend_w = 270.0
    map_x, map_y = margin, margin + title_h
    plot_x, plot_y = margin, map_y + map_h + gap
    legend_x = margin + plot_w + margin
    width = legend_x + legend_w + margin
    height = max(plot_y + plot_h + margin, map_y + 520.0)

    def centre(cell):
        return map_x + (float(cell[0]) + 0.5) * px, map_y + (ny - 1 - float(cell[1]) + 0.5) * px

    def world(point):
        rel = (np.asarray(point, dtype=np.float64)[:2] - scene.origin_array[:2]) / scene.resolution
        return centre(rel)

    svg = _Svg()
    svg.add(f'<svg xmlns="http://www.w3.org/2000/svg" width="{_f(width)}" height="{_f(height)}" '
            f'viewBox="0 0 {_f(width)} {_f(height)}" {_FONT}>')
    title = scene.name or "scene"
    svg.add(f"<title>{escape(f'Vantage plan of {title}')}</title>")
    svg.add(f'<rect x="0" y="0" width="{_f(width)}" height="{_f(height)}" fill="{_BACKGROUND}"/>')
    svg.text(margin, margin + 14, f"{title}: {plan.algorithm} plan, {len(plan.cells)} cells", size=16, weight="bold")
    where = f"{'x'.join(map(str, scene.shape))} cells of {scene.resolution:g} m"
    if layer is not None:
        where += (f"; layer z={layer} ({scene.origin_array[2] + layer * scene.resolution:.2f} m, the goal's), "
                  "paths projected from every layer")
    svg.text(margin, margin + 32, f"{where}; north up", size=12, fill=_DIM)

    # the map: one rectangle per run of equal cells along each row
    svg.add('<g id="map" shape-rendering="crispEdges">')
    for j in range(ny):
        y = map_y + (ny - 1 - j) * px
        i = 0
        while i < nx:
            s = int(shade[i, j])
            run = i
            while run < nx and int(shade[run, j]) == s:
                run += 1
            fill = MARK_COLOURS["obstacle"] if s < 0 else REWARD_COLOURS[s]
            svg.add(f'<rect x="{_f(map_x + i * px)}" y="{_f(y)}" width="{_f((run - i) * px)}" height="{_f(px)}" '
                    f'fill="{fill}"/>')
            i = run
    if px >= 8:
        lines = [f"M{_f(map_x + i * px)} {_f(map_y)}V{_f(map_y + map_h)}" for i in range(nx + 1)]
        lines += [f"M{_f(map_x)} {_f(map_y + j * px)}H{_f(map_x + map_w)}" for j in range(ny + 1)]
        svg.add(f'<path d="{"".join(lines)}" stroke="#000000" stroke-opacity="0.25" stroke-width="1" fill="none"/>')
    svg.add("</g>")

    line_w = max(1.5, 0.14 * px)
    mark_r = max(3.0, 0.3 * px)
    if greedy is not None:
        svg.add(f'<polyline id="greedy-path" points="{svg.points(centre(c) for c in greedy.cells)}" fill="none" '
                f'stroke="{MARK_COLOURS["greedy"]}" stroke-width="{_f(line_w)}" stroke-dasharray="{_f(3 * line_w)} '
                f'{_f(2 * line_w)}" stroke-linejoin="round" stroke-linecap="round"/>')
    svg.add(f'<polyline id="plan-path" points="{svg.points(centre(c) for c in plan.cells)}" fill="none" '
            f'stroke="{MARK_COLOURS["proposed"]}" stroke-width="{_f(1.4 * line_w)}" stroke-linejoin="round" '
            f'stroke-linecap="round"/>')
    tether = _tether_at_goal(scene, plan)
    if tether is not None:
        svg.add(f'<polyline id="tether" points="{svg.points(centre(c) for c in tether)}" fill="none" '
                f'stroke="{MARK_COLOURS["tether"]}" stroke-width="{_f(max(1.0, 0.6 * line_w))}" '
                f'stroke-dasharray="{_f(line_w)} {_f(line_w)}"/>')
    svg.add('<g id="waypoints">')
    for c in plan.cells:
        x, y = centre(c)
        svg.add(f'<circle cx="{_f(x)}" cy="{_f(y)}" r="{_f(max(1.5, 0.1 * px))}" fill="{MARK_COLOURS["proposed"]}"/>')
    svg.add("</g>")
    if tether is not None:
        for c in tether[1:-1]:
            x, y = centre(c)
            svg.add(f'<circle class="contact" cx="{_f(x)}" cy="{_f(y)}" r="{_f(0.8 * mark_r)}" '
                    f'fill="{MARK_COLOURS["contact"]}" stroke="#000000" stroke-width="1"/>')
        x, y = centre(tether[0])
        a = 1.35 * mark_r  # around the start's disc when the tether is anchored at the start
        svg.add(f'<rect id="anchor" x="{_f(x - a)}" y="{_f(y - a)}" width="{_f(2 * a)}" '
                f'height="{_f(2 * a)}" fill="none" stroke="{MARK_COLOURS["anchor"]}" stroke-width="2"/>')
    x, y = centre(plan.cells[0])
    svg.add(f'<circle id="start" cx="{_f(x)}" cy="{_f(y)}" r="{_f(mark_r)}" fill="#ffffff" stroke="#000000" '
            f'stroke-width="1"/>')
    x, y = centre(plan.cells[-1])
    r = 1.2 * mark_r
    diamond = svg.points([(x, y - r), (x + r, y), (x, y + r), (x - r, y)])
    svg.add(f'<polygon id="goal" points="{diamond}" fill="{MARK_COLOURS["goal"]}" stroke="#000000" stroke-width="1"/>')
    poi_note = ""
    if scene.poi is not None:
        x, y = world(scene.poi.position)
        if map_x <= x <= map_x + map_w and map_y <= y <= map_y + map_h:
            svg.add(f'<circle id="poi" cx="{_f(x)}" cy="{_f(y)}" r="{_f(mark_r)}" fill="{MARK_COLOURS["poi"]}" '
                    f'stroke="#000000" stroke-width="1"/>')
            if scene.poi.facing is not None and any(scene.poi.facing[:2]):
                f = np.asarray(scene.poi.facing[:2], dtype=np.float64)
                f = f / np.linalg.norm(f) * 2.5 * mark_r
                svg.add(f'<line x1="{_f(x)}" y1="{_f(y)}" x2="{_f(x + f[0])}" y2="{_f(y - f[1])}" '
                        f'stroke="{MARK_COLOURS["poi"]}" stroke-width="2"/>')
        else:
            p = ", ".join(f"{v:g}" for v in scene.poi.position)
            poi_note = f"point of interest at ({p}) m, outside the map"
    if px >= 10:  # the console's letters, where they fit
        for cell, letter in ((plan.cells[0], "S"), (plan.cells[-1], "G")):
            x, y = centre(cell)
            svg.text(x, y + 0.28 * mark_r * 1.4, letter, size=_f(1.1 * mark_r), fill="#000000", anchor="middle",
                     weight="bold")
    # scale bar and north arrow under the map
    bar_m = _nice(min(map_w / px * scene.resolution / 3, 1e5))
    bar_px = bar_m / scene.resolution * px
    by = map_y + map_h + 14
    svg.add(f'<path d="M{_f(map_x)} {_f(by)}h{_f(bar_px)}" stroke="{_TEXT}" stroke-width="3"/>')
    svg.text(map_x + bar_px + 6, by + 4, f"{bar_m:g} m", size=11, fill=_DIM)
    svg.text(map_x + map_w, by + 4, "N \u2191", size=12, fill=_DIM, anchor="end")

    _risk_plot(svg, rm, plan, greedy, plot_x, plot_y, plot_w, plot_h)
    _legend(svg, scene, plan, greedy, tether is not None, poi_note, legend_x, map_y, legend_w, greedy_label)
    svg.add("</svg>")
    return "\n".join(svg.parts) + "\n"


def _risk_plot(svg: _Svg, rm: RiskModel, plan, greedy, x0, y0, w, h) -> None:
    """Cumulative risk per waypoint: the plan's, and the greedy path's for comparison."""
    series = [("risk-plot", rm.cumulative_risk(plan.cells), MARK_COLOURS["proposed"], "")]
    if greedy is not None:
        series.append(("greedy-risk-plot", rm.cumulative_risk(greedy.cells), MARK_COLOURS["greedy"], "6 4"))
    left, bottom, top = 56.0, 34.0, 22.0
    ax_x, ax_y, ax_w, ax_h = x0 + left, y0 + top, w - left - 8, h - top - bottom
    n_max = max(len(s[1]) for s in series)
    y_max = max(max(s[1]) for s in series) * 1.05 or 1.0
    x_span = max(n_max - 1, 1)

    def at(k, r):
        return ax_x + ax_w * k / x_span, ax_y + ax_h * (1 - r / y_max)

    svg.add('<g id="risk">')
    svg.text(x0, y0 + 12, "cumulative risk along the path (total risk of the path up to each waypoint)", size=12)
    svg.add(f'<rect x="{_f(ax_x)}" y="{_f(ax_y)}" width="{_f(ax_w)}" height="{_f(ax_h)}" fill="#1b2026" '
            f'stroke="{_DIM}" stroke-width="1"/>')
    for frac in (0.0, 0.5, 1.0):
        value = frac * y_max
        _, y = at(0, value)
        svg.add(f'<path d="M{_f(ax_x - 4)} {_f(y)}H{_f(ax_x)}" stroke="{_DIM}"/>')
        svg.text(ax_x - 7, y + 4, f"{value:.3g}", size=10, fill=_DIM, anchor="end")
    for k in sorted({0, (n_max - 1) // 2, n_max - 1}):
        x, _ = at(k, 0)
        svg.add(f'<path d="M{_f(x)} {_f(ax_y + ax_h)}v4" stroke="{_DIM}"/>')
        svg.text(x, ax_y + ax_h + 15, str(k), size=10, fill=_DIM, anchor="middle")
    svg.text(ax_x + ax_w / 2, ax_y + ax_h + 29, "waypoint (path index)", size=10, fill=_DIM, anchor="middle")
    for ident, values, colour, dash in series:
        pts = [at(k, r) for k, r in enumerate(values)]
        dashed = f' stroke-dasharray="{dash}"' if dash else ""
        svg.add(f'<polyline id="{ident}" points="{svg.points(pts)}" fill="none" stroke="{colour}" stroke-width="2"'
                f'{dashed}/>')
        if not dash:
            for x, y in pts:
                svg.add(f'<circle cx="{_f(x)}" cy="{_f(y)}" r="2.5" fill="{colour}"/>')
    svg.add("</g>")


def _legend(svg: _Svg, scene, plan, greedy, has_tether: bool, poi_note: str, x0, y0, w,
            greedy_label: str | None = None) -> None:
    svg.add('<g id="legend">')
    y = y0 + 4
    svg.text(x0, y + 10, "legend", size=13, weight="bold")
    y += 26

    def entry(sample: str, label: str) -> None:
        nonlocal y
        svg.add(sample.format(x=_f(x0), xm=_f(x0 + 14), x2=_f(x0 + 28), y=_f(y), y1=_f(y - 6), y2=_f(y + 6)))
        svg.text(x0 + 38, y + 4, label, size=12)
        y += 20

    line = '<path d="M{x} {y}H{x2}" stroke="%s" stroke-width="3"%s/>'
    entry(line % (MARK_COLOURS["proposed"], ""), f"plan: {len(plan.cells)} waypoints")
    if greedy is not None:
        entry(line % (MARK_COLOURS["greedy"], ' stroke-dasharray="6 4"'),
              greedy_label or "greedy: best single viewpoint")
    if has_tether:
        entry(line % (MARK_COLOURS["tether"], ' stroke-dasharray="3 3"'), "tether at the viewpoint")
        entry(f'<rect x="{{x}}" y="{{y1}}" width="12" height="12" fill="none" stroke="{MARK_COLOURS["anchor"]}" '
              'stroke-width="2"/>', "tether anchor")
        entry(f'<circle cx="{{xm}}" cy="{{y}}" r="5" fill="{MARK_COLOURS["contact"]}"/>', "tether contact point")
    entry('<circle cx="{xm}" cy="{y}" r="6" fill="#ffffff"/>', "start")
    entry(f'<path d="M{{xm}} {{y1}}l7 6l-7 6l-7 -6z" fill="{MARK_COLOURS["goal"]}"/>', "goal: the viewpoint")
    if scene.poi is not None:
        entry(f'<circle cx="{{xm}}" cy="{{y}}" r="6" fill="{MARK_COLOURS["poi"]}"/>',
              poi_note or "point of interest (line: facing)")
    entry(f'<rect x="{{x}}" y="{{y1}}" width="28" height="12" fill="{MARK_COLOURS["obstacle"]}"/>', "obstacle")
    # the reward scale: one swatch per shade, none .. best
    for k, colour in enumerate(REWARD_COLOURS):
        svg.add(f'<rect x="{_f(x0 + 16 * k)}" y="{_f(y - 6)}" width="16" height="12" fill="{colour}"/>')
    svg.text(x0 + 16 * len(REWARD_COLOURS) + 8, y + 4, "reward: none .. high", size=12)
    y += 32

    rows = [("utility", f"{plan.utility:.4f}", "reward / risk"), ("reward", f"{plan.reward:.4f}", "discounted"),
            ("risk", f"{plan.risk:.4f}", "")]
    svg.text(x0, y, "plan", size=13, weight="bold")
    y += 18
    for name, value, note in rows:
        svg.text(x0, y, name, size=12, fill=_DIM)
        svg.text(x0 + 70, y, value, size=12)
        svg.text(x0 + 140, y, note, size=11, fill=_DIM)
        y += 17
    for row in plan.breakdown:
        if row["kind"] == "floor" or row["contribution"] == 0:
            continue
        svg.text(x0 + 10, y, row["element"], size=11, fill=_DIM)
        svg.text(x0 + 130, y, f"{row['contribution']:.4f}", size=11)
        y += 15
    if greedy is not None:
        y += 8
        svg.text(x0, y, (greedy_label or "greedy").split(":")[0], size=13, weight="bold")
        y += 18
        for name, value in (("utility", greedy.utility), ("reward", greedy.reward), ("risk", greedy.risk)):
            svg.text(x0, y, name, size=12, fill=_DIM)
            svg.text(x0 + 70, y, f"{value:.4f}", size=12)
            y += 17
    svg.add("</g>")


# -- writing -----------------------------------------------------------------------------


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _write(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` whole or not at all (a temporary file, renamed)."""
    folder = path.parent if str(path.parent) else Path(".")
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=folder)
    except OSError as e:
        raise ExportError(f"cannot write {path}: {e.strerror or e}") from None
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="\n") as f:
            f.write(text)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp's file is private; an export is an ordinary file
        os.replace(tmp, path)
    except OSError as e:
        os.unlink(tmp)
        raise ExportError(f"cannot write {path}: {e.strerror or e}") from None


def check_exports(paths, scene) -> list[str]:
    """The format of every export file, checked before anything is planned or written.

    Raises
    ------
    ExportError
        An unknown extension.
    SceneError
        ``geo`` when a mission file is asked for and the scene has no geo-reference.
    """
    formats = [export_format(p) for p in paths]
    geo_wanted = sorted({f for f in formats if f in GEO_FORMATS})
    if geo_wanted:
        _require_geo(scene, " and ".join(geo_wanted) + " files")
    return formats


def write_exports(paths, scene, plan, *, greedy=None, risk_model: RiskModel | None = None,
                  speed: float = DEFAULT_SPEED) -> list[Path]:
    """Write the plan to every file of ``paths``, each in the format its extension names.

    Every format is checked (and the geo-reference, if a mission file is asked for)
    before any file is written.

    Raises
    ------
    ExportError
        An unknown extension, or a file that cannot be written.
    SceneError
        ``geo`` when a mission file is asked for and the scene has no geo-reference.
    """
    paths = [Path(p) for p in paths]
    formats = check_exports(paths, scene)
    mission = geo_mission(scene, plan) if any(f in GEO_FORMATS for f in formats) else None
    for path, fmt in zip(paths, formats):
        if fmt == ".plan":
            text = json.dumps(qgc_plan(mission, speed=speed), indent=4, allow_nan=False) + "\n"
        elif fmt == ".waypoints":
            text = waypoints_text(mission)
        else:
            text = plan_svg(scene, plan, greedy=greedy, risk_model=risk_model)
        _write(path, text)
    return paths
