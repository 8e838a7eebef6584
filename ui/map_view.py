"""The map: the occupancy grid top-down, north up (+y, cell index j), east right (+x,
cell index i), as in ``vantage plan`` (mission/render.py).

:func:`map_cells` does the drawing into a grid of ``(character, style)`` pairs of a given
size, so tests can assert on characters; :class:`MapView` is the widget that shows it
and redraws on resize. Each grid cell takes ``sx`` columns and ``sy`` rows (a cell is
about square on screen with ``sx = 2 sy``); a grid larger than the widget is shown with
several cells per character, the most important thing in the block winning.

It shares the reward shades (:data:`mission.render.SHADES`,
:func:`mission.render.reward_shades`) with the ``vantage plan`` text renderer but not
its drawing: that one prints one framed character per cell without styles, while the
console fits the widget, colours the rewards and draws the live marks (vehicle heading,
tether and contacts, greedy and flying paths) by priority.
"""

from __future__ import annotations

import math

import numpy as np
from rich.text import Text
from textual.reactive import reactive
from textual.widget import Widget

from mission.render import MARK_COLOURS, REWARD_COLOURS, SHADES, reward_shades
from planner.geometry import line_cells

__all__ = ["MapView", "map_cells", "LEGEND", "heading_arrow"]

ARROWS = "→↗↑↖←↙↓↘"
LEGEND = "# obstacle  o proposed  * flying  ~ greedy  t tether  A anchor  P POI  G goal  arrow vehicle"

# What each mark is drawn as, and how much it matters when several share a character (the
# colours are mission.render's, which the exported picture uses too).
_GLYPHS = {
    "obstacle": ("#", "bold #e0e0e0 on {}", 10),
    "greedy": ("~", "bold {}", 20),
    "tether": ("t", "{}", 25),
    "proposed": ("o", "bold {}", 30),
    "approved": ("*", "bold {}", 40),
    "contact": ("c", "bold {}", 45),
    "anchor": ("A", "bold {}", 50),
    "poi": ("P", "bold {}", 60),
    "goal": ("G", "bold {}", 70),
    "vehicle": ("@", "bold {}", 90),
}
_MARKS = {name: (ch, style.format(MARK_COLOURS[name]), rank) for name, (ch, style, rank) in _GLYPHS.items()}

#: Marks drawn across the whole cell (lines); the others take one character.
_LINES = ("greedy", "tether", "proposed", "approved")


def heading_arrow(yaw: float | None) -> str:
    """The arrow nearest a heading (radians counter-clockwise from East); ``@`` when unknown."""
    if yaw is None or not math.isfinite(yaw):
        return "@"
    return ARROWS[int(round(yaw / (math.pi / 4))) % 8]


def _layers(model, layer):
    """The blocked and quality layers shown, and the layer index (None for 2-D)."""
    scene = model.scene
    blocked, quality = scene.blocked, scene.viewpoint_quality
    if blocked.ndim == 3:
        z = min(max(layer, 0), blocked.shape[2] - 1)
        return blocked[:, :, z], quality[:, :, z], z
    return blocked, quality, None


def cell_marks(model, layer: int = 0):
    """Per grid cell: the shade index (0..6, -1 blocked) and the mark with the highest
    priority (or None), for the 2-D map or one layer of a 3-D map."""
    scene = model.scene
    blocked, quality, z = _layers(model, layer)
    nx, ny = blocked.shape
    shade = np.where(blocked, -1, reward_shades(quality))
    marks: dict[tuple[int, int], str] = {}

    def put(cell, what):
        if cell is None:
            return
        i, j = int(cell[0]), int(cell[1])
        if 0 <= i < nx and 0 <= j < ny:
            old = marks.get((i, j))
            if old is None or _MARKS[what][2] >= _MARKS[old][2]:
                marks[(i, j)] = what

    def path(cells, what):
        for a, b in zip(cells, cells[1:]):
            for c in line_cells(a[:2], b[:2]):
                put(c, what)
        if len(cells) == 1:
            put(cells[0], what)

    greedy = model.greedy()
    if greedy:
        path(greedy["path"], "greedy")
    plan, flying = model.plan, model.approved_plan
    vehicle_cell = None
    pos = model.vehicle_position()
    if pos is not None:
        vehicle_cell = scene.world_to_cell(pos)
    tether = scene.tether
    if tether is not None and (vehicle_cell is not None or plan is not None):
        end = vehicle_cell if vehicle_cell is not None else tuple(plan["path"][0])
        contacts = model.tether_contacts()
        if contacts is None:  # no vehicle snapshot with them: the map's own contacts
            contacts = [tuple(c) for c in tether.contacts]
        anchored = model.home_cell() is not None or model.map_fields.get("start") is not None or \
            (model.map_fields.get("tether") or {}).get("anchor") is not None
        if anchored:  # (a map without a start, no home yet: where the reel is is not known)
            path([tuple(tether.anchor), *contacts, tuple(end)], "tether")
            for c in contacts:
                put(c, "contact")
            put(tether.anchor, "anchor")
    if plan is not None and plan["state"] in ("proposed",):
        path([tuple(c) for c in plan["path"]], "proposed")
        put(plan["path"][-1], "goal")
    if flying is not None:
        path([tuple(c) for c in flying["path"]], "approved")
        put(flying["path"][-1], "goal")
    if scene.poi is not None:
        put(scene.world_to_cell(scene.poi.position), "poi")
    if vehicle_cell is not None:
        put(vehicle_cell, "vehicle")
    return shade, marks


def map_cells(model, width: int, height: int, layer: int = 0) -> list[list[tuple[str, str]]]:
    """The map drawn into ``height`` rows of ``width`` ``(character, style)`` pairs.

    Row 0 is the north edge. Empty rows and columns beyond the map are spaces.
    """
    blank = [[(" ", "")] * width for _ in range(height)]
    if model.scene is None or width < 1 or height < 1:
        return blank
    shade, marks = cell_marks(model, layer)
    nx, ny = shade.shape
    # Integer zoom with square-ish cells (a terminal character is about twice as tall as wide).
    sy = max(1, min(height // ny, width // (2 * nx)))
    sx = 2 * sy
    if width // nx < 1 or height // ny < 1:  # shrink: several cells per character
        sx = sy = 0
    arrow = heading_arrow(model.vehicle_yaw())
    rows = blank
    if sx:
        cols, lines = nx * sx, ny * sy
        for r in range(min(lines, height)):
            j = ny - 1 - r // sy
            for c in range(min(cols, width)):
                i = c // sx
                first = c % sx == 0 and r % sy == (sy - 1) // 2
                mark = marks.get((i, j))
                if not first and mark not in _LINES:  # a point mark takes one character of its cell
                    mark = None
                rows[r][c] = _glyph(shade[i, j], mark, arrow)
        return rows
    kx, ky = math.ceil(nx / width), math.ceil(ny / height)
    for r in range(min(math.ceil(ny / ky), height)):
        j_hi = ny - r * ky
        js = range(max(0, j_hi - ky), j_hi)
        for c in range(min(math.ceil(nx / kx), width)):
            is_ = range(c * kx, min(nx, (c + 1) * kx))
            best, best_p = None, -1
            for i in is_:
                for j in js:
                    m = marks.get((i, j))
                    if m is not None and _MARKS[m][2] > best_p:
                        best, best_p = m, _MARKS[m][2]
            block = shade[is_[0]:is_[-1] + 1, js[0]:js[-1] + 1]
            s = -1 if (block < 0).any() else int(block.max())  # a thin wall must not vanish
            rows[r][c] = _glyph(s, best, arrow)
    return rows


def _glyph(shade: int, mark: str | None, arrow: str) -> tuple[str, str]:
    if shade < 0:
        if mark is None or mark in _LINES or mark == "obstacle":
            return _MARKS["obstacle"][:2]
        # a point (the vehicle, say) inside an obstacle must still be seen
        return (arrow if mark == "vehicle" else _MARKS[mark][0]), f"{_MARKS[mark][1]} on {MARK_COLOURS['obstacle']}"
    bg = REWARD_COLOURS[shade]
    if mark is None or mark == "obstacle":
        return (SHADES[shade] if shade else " ", f"#9aa0a6 on {bg}")
    ch, style, _ = _MARKS[mark]
    if mark == "vehicle":
        ch = arrow
    return ch, f"{style} on {bg}"


class MapView(Widget, can_focus=True):
    """The map widget; ``layer`` picks the altitude layer of a 3-D map."""

    DEFAULT_CSS = """
    MapView { height: 1fr; width: 1fr; min-width: 20; min-height: 6; }
    """

    altitude_layer = reactive(0)

    def __init__(self, model, **kwargs):
        super().__init__(**kwargs)
        self.model = model

    def title(self) -> str:
        scene = self.model.scene
        if scene is None:
            return "map: no map yet"
        name = scene.name or "map"
        dims = "x".join(map(str, scene.shape))
        if scene.ndim == 3:
            z = min(max(self.altitude_layer, 0), scene.shape[2] - 1)
            alt = scene.origin_array[2] + z * scene.resolution
            return f"{name} {dims} @{scene.resolution:g} m, layer {z} ({alt:.2f} m)"
        return f"{name} {dims} @{scene.resolution:g} m"

    def render(self):
        width, height = self.size.width, self.size.height
        if self.model.scene is None:
            return Text("waiting for a map ...", style="dim")
        text = Text(no_wrap=True, overflow="crop")
        for k, row in enumerate(map_cells(self.model, width, height, self.altitude_layer)):
            if k:
                text.append("\n")
            for ch, style in row:
                text.append(ch, style or None)
        return text

    def text_rows(self) -> list[str]:
        """The characters on screen, row by row (for tests)."""
        return ["".join(ch for ch, _ in row)
                for row in map_cells(self.model, self.size.width, self.size.height, self.altitude_layer)]
