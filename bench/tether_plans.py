"""How the tether model changes plans: approx plans on seeded random tethered 2-D scenes.

``python -m bench.tether_plans measure OUT.json`` plans 100 scenes (12 x 12 cells of 0.5 m,
20 % obstacles, a 4 m tether anchored at a random start, 4- and 8-connected, seeds 0-49)
and writes each plan's path, utility, longest tether and most contacts.
``python -m bench.tether_plans compare OLD.json NEW.json`` says how many plans differ and,
for the old plans that wrapped the tether, their longest tether under the old numbers and
under the model in this checkout (the same paths). Run ``measure`` in two checkouts (before
and after a change of planner/tether.py) to compare them; docs/risk-model.md has the
numbers for the taut string.
"""

from __future__ import annotations

import json
import sys

from planner import Problem, get_planner

from .scenes import grid_scene

__all__ = ["measure", "compare"]


def _scene(conn: int, seed: int):
    return grid_scene((12, 12), conn, obstacles=0.2, seed=seed, resolution=0.5, tether=4.0, start="random")


def measure() -> list[dict]:
    out = []
    for conn in (4, 8):
        for seed in range(50):
            scene = _scene(conn, seed)
            plan = get_planner("approx").solve(Problem(scene))
            ev = Problem(scene).risk_model.evaluate(plan.cells)
            out.append({"conn": conn, "seed": seed, "path": [list(c) for c in plan.cells], "utility": plan.utility,
                        "tlen": max(ev.tether_length), "tcp": max(ev.contacts)})
    return out


def compare(old: list[dict], new: list[dict]) -> str:
    changed = [(a, b) for a, b in zip(old, new) if a["path"] != b["path"]]
    lines = [f"scenes {len(old)}, plans changed {len(changed)}"]
    wrapped = []
    for a in old:
        if a["tcp"] > 0:
            ev = Problem(_scene(a["conn"], a["seed"])).risk_model.evaluate([tuple(c) for c in a["path"]])
            wrapped.append((a["tlen"], max(ev.tether_length), a["tcp"], max(ev.contacts)))
    if wrapped:
        n = len(wrapped)
        lines.append(f"old plans that wrap the tether: {n}; longest tether, mean {sum(w[0] for w in wrapped) / n:.3f}"
                     f" -> {sum(w[1] for w in wrapped) / n:.3f} m, largest cut "
                     f"{max(w[0] - w[1] for w in wrapped):.3f} m ({max((w[0] - w[1]) / w[0] for w in wrapped):.1%});"
                     f" contacts {sum(w[2] for w in wrapped)} -> {sum(w[3] for w in wrapped)}")
    for a, b in changed:
        lines.append(f"  {a['conn']}-conn seed {a['seed']}: utility {a['utility']:.4f} -> {b['utility']:.4f}, "
                     f"longest tether {a['tlen']:.3f} -> {b['tlen']:.3f} m")
    return "\n".join(lines)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) == 2 and argv[0] == "measure":
        with open(argv[1], "w") as f:
            json.dump(measure(), f)
        return 0
    if len(argv) == 3 and argv[0] == "compare":
        with open(argv[1]) as f, open(argv[2]) as g:
            print(compare(json.load(f), json.load(g)))
        return 0
    print("usage: python -m bench.tether_plans measure OUT.json | compare OLD.json NEW.json", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
