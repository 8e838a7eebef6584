"""Text rendering of scenes and plans for the terminal (``vantage plan``).

The console's map (ui/map_view.py) shares :data:`SHADES` and :func:`reward_shades` with
this renderer but draws on its own: it fits any widget size (zoom, or several cells per
character with the most important mark winning), styles every character, and shows the
live marks (vehicle heading, tether line and contacts, greedy and flying paths) a printed
plan does not have. This renderer prints one character per cell, framed, every layer the
path visits, for a terminal or a file. The console and the exported picture
(:mod:`mission.export`) share the colours: :data:`REWARD_COLOURS`, :data:`MARK_COLOURS`.
"""

from __future__ import annotations

import numpy as np

__all__ = ["render_map", "format_plan", "reward_shades", "SHADES", "REWARD_COLOURS", "MARK_COLOURS"]

#: Reward shades from none to best.
SHADES = " .:-=+%"
#: The colour of each shade (index into :data:`SHADES`), low to high: the background of a
#: free cell in the console and its fill in the exported picture.
REWARD_COLOURS = ("#202830", "#1d3b4f", "#1f5560", "#27705c", "#4f8a3c", "#8f9a2a", "#c09020")
#: The colour of each mark on a map, in the console and in the exported picture.
MARK_COLOURS = {
    "obstacle": "#606060",
    "greedy": "#ff80ff",
    "tether": "#b0b0b0",
    "proposed": "#ffd700",
    "approved": "#40ff40",
    "contact": "#ff8040",
    "anchor": "#ffffff",
    "poi": "#00e0ff",
    "goal": "#ffd700",
    "vehicle": "#ff4040",
}
LEGEND = ("# obstacle  S start  G goal  o path  A tether anchor  P point of interest  "
          f"reward: '{SHADES[1]}' low .. '{SHADES[-1]}' high")


def reward_shades(quality: np.ndarray) -> np.ndarray:
    """Per cell, the index into :data:`SHADES` of its viewpoint quality: 0 for none,
    1 .. ``len(SHADES) - 1`` scaled to the best cell of ``quality`` (rounded half to even).

    >>> reward_shades(np.array([[0.0, 0.1], [0.5, 1.0]])).tolist()
    [[0, 1], [3, 6]]
    """
    quality = np.asarray(quality, dtype=np.float64)
    qmax = float(quality.max()) if quality.size and quality.max() > 0 else 1.0
    shade = np.where(quality > 0, 1 + np.rint((len(SHADES) - 2) * quality / qmax), 0).astype(int)
    return np.clip(shade, 0, len(SHADES) - 1)


def _layer(scene, plan, z=None):
    """Rows of characters, north up, east right, for one layer (2-D: the map)."""
    blocked = scene.blocked if z is None else scene.blocked[:, :, z]
    q = scene.viewpoint_quality if z is None else scene.viewpoint_quality[:, :, z]
    nx, ny = blocked.shape
    chars = np.array(list(SHADES), dtype="<U1")[reward_shades(q)]
    chars[blocked] = "#"

    def put(cell, ch):
        if z is None or cell[2] == z:
            chars[cell[0], cell[1]] = ch

    if plan is not None:
        for c in plan.cells:
            put(c, "o")
    if scene.poi is not None:
        pc = scene.world_to_cell(scene.poi.position)
        if all(0 <= c < n for c, n in zip(pc, scene.shape)):
            put(pc, "P")
    if scene.tether is not None and tuple(scene.tether.anchor) != tuple(scene.start):
        put(scene.tether.anchor, "A")
    if plan is not None:
        put(plan.cells[-1], "G")
    put(scene.start, "S")
    # north (+y, index j) up, east (+x, index i) right
    return ["".join(chars[i, j] for i in range(nx)) for j in reversed(range(ny))]


def render_map(scene, plan=None) -> str:
    """The scene top-down with obstacles, rewards and the path; 3-D scenes one block per
    layer that the path (or the start) occupies."""
    def frame(rows):
        edge = "+" + "-" * len(rows[0]) + "+"
        return [edge] + [f"|{r}|" for r in rows] + [edge]

    if scene.ndim == 2:
        lines = frame(_layer(scene, plan))
    else:
        layers = sorted({c[2] for c in (plan.cells if plan else [scene.start])})
        lines = []
        for z in layers:
            lines.append(f"layer z={z} ({scene.origin_array[2] + z * scene.resolution:.2f} m)")
            lines += frame(_layer(scene, plan, z))
    return "\n".join(lines + [LEGEND])


def format_plan(scene, plan) -> str:
    """The numbers of a plan: utility, reward, risk and its breakdown, stats."""
    out = [
        f"scene      {scene.name or '-'}  ({'x'.join(map(str, scene.shape))} cells, "
        f"{scene.resolution:g} m, connectivity {scene.connectivity}, gamma {scene.gamma:g})",
        f"algorithm  {plan.algorithm}",
        f"path       {len(plan.cells)} cells: {plan.cells[0]} -> {plan.cells[-1]}",
        f"utility    {plan.utility:.4f}   (reward / risk)",
        f"reward     {plan.reward:.4f}   (discounted viewpoint quality)",
        f"risk       {plan.risk:.4f}   ({scene.risk.combination} combination, docs/risk-model.md)",
    ]
    for row in plan.breakdown:
        value = row["value"]
        shown = f"{value:.3f} {row['unit']}" if row["kind"] != "floor" else ""
        note = f"  ({row['note']})" if row.get("note") else ""
        out.append(f"  {row['element']:<16} {row['contribution']:8.4f}   level {row['risk']:.3f}  {shown}{note}")
    stats = ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in plan.stats.items())
    out.append(f"stats      {stats}")
    if getattr(plan, "tether", None) is not None:
        out.append(tether_line(plan.tether))
    return "\n".join(out)


def tether_line(tether: dict) -> str:
    """The plan's tether in one line (:attr:`planner.Plan.tether`): the longest the bound
    gets along the path against the limit, and the longest estimate; in 2-D both are the
    taut string's exact length. Where the bound is the route, the bound at the cell where
    coming home along the path costs most, plus that way home (and the reserve owed at
    the start, when there is one), which together are what the limit holds."""
    bound, estimate = max(tether["length_bound"]), max(tether["length_estimate"])
    limit = f"limit {tether['max_length']:g} m"
    if tether.get("bound") == "exact":
        return f"tether     {bound:.3f} m ({limit}), exact"
    if tether.get("bound") == "extruded":
        return f"tether     bound {bound:.3f} m ({limit}, exact: extruded world), estimate {estimate:.3f} m"
    home = tether["home_bound"]
    k = home.index(max(home))
    way = f"way home {tether['way_home'][k]:.3f} m"
    if tether.get("reserve"):
        way += f" ({tether['reserve']:.3f} m owed at the start)"
    return (f"tether     bound {tether['length_bound'][k]:.3f} m + {way} = {home[k]:.3f} m ({limit}, laid + route), "
            f"estimate {estimate:.3f} m")
