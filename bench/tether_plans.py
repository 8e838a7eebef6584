"""How the tether model changes plans: approx plans on seeded random tethered 2-D scenes.

``python -m bench.tether_plans measure OUT.json`` plans 100 scenes (12 x 12 cells of 0.5 m,
20 % obstacles, a 4 m tether anchored at a random start, 4- and 8-connected, seeds 0-49)
and writes each plan's path, utility, longest tether and most contacts.
``python -m bench.tether_plans compare OLD.json NEW.json`` says how many plans differ and,
for the old plans that wrapped the tether, their longest tether under the old numbers and
under the model in this checkout (the same paths). Run ``measure`` in two checkouts (before
and after a change of planner/tether.py) to compare them; docs/risk-model.md has the
numbers for the taut string.

``python -m bench.tether_plans measure-3d OUT.json`` plans tethered 3-D scenes whose bound is
the route (random 7 x 7 x 4 26-connected scenes, 20 % obstacles, 0.5 m cells, seeds 0-39,
the tether anchored at a random start, and the bundled ``demo-3d``, at several tether
lengths) with approx and writes each plan's path, utility, longest bound and the bound
once flown back home along the path (the bound plus the path's length: the way home from
the start, no reserve). ``compare-3d OLD.json NEW.json`` says per set how many plans
differ, how many old plans could not come home within the tether by the bound, and the
utility and length before and after: docs/risk-model.md has the numbers for the way home
budgeted in the planner.
"""

from __future__ import annotations

import json
import math
import sys

from planner import Problem, get_planner

from .scenes import grid_scene

__all__ = ["measure", "compare", "measure_3d", "compare_3d"]

#: The 3-D sets of measure_3d: (name, tether lengths in metres).
SETS_3D = (("random", (1e3, 6.0, 4.0, 3.0)), ("demo-3d", (6.0, 5.0, 4.0, 3.0, 2.5)))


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


def _scenes_3d(name: str, tether: float, seeds: int):
    from planner.scene import scene_from_dict, scene_to_dict

    if name == "demo-3d":
        from mission.scenes import load_scene

        data = scene_to_dict(load_scene("demo-3d"))
        data["tether"] = {**data["tether"], "max_length": tether}
        yield 0, scene_from_dict(data)
        return
    for seed in range(seeds):
        yield seed, grid_scene((7, 7, 4), 26, obstacles=0.2, seed=seed, resolution=0.5, tether=tether, start="random")


def measure_3d(sets=SETS_3D, seeds: int = 40) -> list[dict]:
    out = []
    for name, tethers in sets:
        for tether in tethers:
            for seed, scene in _scenes_3d(name, tether, seeds):
                plan = get_planner("approx").solve(Problem(scene))
                cells = [tuple(c) for c in plan.cells]
                flown = sum(math.dist(a, b) for a, b in zip(cells[:-1], cells[1:])) * scene.resolution
                bound = plan.tether["length_bound"]
                out.append({"set": name, "tether": tether, "seed": seed, "path": [list(c) for c in cells],
                            "utility": plan.utility, "bound": max(bound), "home": bound[-1] + flown,
                            "length": flown})
    return out


def compare_3d(old: list[dict], new: list[dict]) -> str:
    lines = []
    keys = sorted({(a["set"], a["tether"]) for a in old}, key=lambda k: (k[0] != "random", k[0], -k[1]))
    for key in keys:
        pairs = [(a, b) for a, b in zip(old, new) if (a["set"], a["tether"]) == key]
        assert all((a["set"], a["tether"], a["seed"]) == (b["set"], b["tether"], b["seed"]) for a, b in pairs)
        n = len(pairs)
        changed = [(a, b) for a, b in pairs if a["path"] != b["path"]]
        stranded = sum(a["home"] > a["tether"] + 1e-9 for a, _ in pairs)
        over = sum(b["home"] > b["tether"] + 1e-9 for _, b in pairs)
        u_old, u_new = sum(a["utility"] for a, _ in pairs) / n, sum(b["utility"] for _, b in pairs) / n
        worst = min((b["utility"] / a["utility"] - 1 for a, b in pairs if a["utility"] > 0), default=0.0)
        cells = (sum(len(a["path"]) for a, _ in pairs) / n, sum(len(b["path"]) for _, b in pairs) / n)
        lines.append(f"{key[0]} tether {key[1]:g} m: plans {n}, changed {len(changed)}, old plans that could not "
                     f"come home by the bound {stranded} (new {over}); utility mean {u_old:.4f} -> {u_new:.4f}, "
                     f"worst {worst:+.1%}; cells mean {cells[0]:.2f} -> {cells[1]:.2f}")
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
    if len(argv) == 2 and argv[0] == "measure-3d":
        with open(argv[1], "w") as f:
            json.dump(measure_3d(), f)
        return 0
    if len(argv) == 3 and argv[0] == "compare-3d":
        with open(argv[1]) as f, open(argv[2]) as g:
            print(compare_3d(json.load(f), json.load(g)))
        return 0
    print("usage: python -m bench.tether_plans measure OUT.json | compare OLD.json NEW.json | "
          "measure-3d OUT.json | compare-3d OLD.json NEW.json", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
