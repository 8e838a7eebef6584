"""Text rendering of scenes and plans for the terminal (``vantage plan``)."""

from __future__ import annotations

import numpy as np

__all__ = ["render_map", "format_plan"]

#: Reward shades from none to best.
SHADES = " .:-=+%"
LEGEND = ("# obstacle  S start  G goal  o path  A tether anchor  P point of interest  "
          f"reward: '{SHADES[1]}' low .. '{SHADES[-1]}' high")


def _layer(scene, plan, z=None):
    """Rows of characters, north up, east right, for one layer (2-D: the map)."""
    blocked = scene.blocked if z is None else scene.blocked[:, :, z]
    q = scene.viewpoint_quality if z is None else scene.viewpoint_quality[:, :, z]
    qmax = float(q.max()) if q.size and q.max() > 0 else 1.0
    nx, ny = blocked.shape
    chars = np.full((nx, ny), " ", dtype="<U1")
    for i in range(nx):
        for j in range(ny):
            if blocked[i, j]:
                chars[i, j] = "#"
            elif q[i, j] > 0:
                k = 1 + int(round((len(SHADES) - 2) * q[i, j] / qmax))
                chars[i, j] = SHADES[min(k, len(SHADES) - 1)]
            else:
                chars[i, j] = SHADES[0]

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
        f"risk       {plan.risk:.4f}",
    ]
    for row in plan.breakdown:
        value = row["value"]
        shown = f"{value:.3f} {row['unit']}" if row["kind"] != "floor" else ""
        out.append(f"  {row['element']:<16} {row['contribution']:8.4f}   level {row['risk']:.3f}  {shown}")
    stats = ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in plan.stats.items())
    out.append(f"stats      {stats}")
    return "\n".join(out)
