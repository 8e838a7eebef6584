"""Regenerate the bundled scenes of the paper's figures: python -m mission.data.make_paper_scenes

Writes ``paper-corridors``, ``paper-approx-gap`` and ``paper-narrow-pass`` into
``mission/data/scenes/`` (docs/paper.md shows each and what Vantage computes on it).

- ``paper-corridors`` (Sec. III, Fig. 1): two corridors one cell wide from the start to the
  one rewarding cell, 14 moves each; path B turns twice, path A six times. Drawn in
  :data:`CORRIDOR_SKETCH`, where the letters mark the two paths.
- ``paper-approx-gap`` (Sec. IV, Fig. 2): a 4x4 grid, 4-connected, where approx's plan (Alg.
  2+3) is worse than the optimum. Found by :func:`find_approx_gap`, a seeded search over
  random grids (the smallest explainable case: fewest rewarding cells, then obstacles).
- ``paper-narrow-pass`` (Fig. 5, Sec. V): the demonstration space, the map of ``demo-2d``
  (made by make_demo_scenes.py) under the figure's name.
"""

from __future__ import annotations

import json
import random
import sys
from pathlib import Path

import numpy as np

from planner.scene import occupancy_from_rows, occupancy_to_rows

__all__ = ["CORRIDOR_SKETCH", "corridor_paths", "corridor_scene", "find_approx_gap", "approx_gap_scene",
           "narrow_pass_scene", "SCENES_DIR", "main"]

SCENES_DIR = Path(__file__).resolve().parent / "scenes"

#: Top-down (north up, east right): ``#`` wall, ``S`` start, ``G`` the viewpoint, ``a`` the
#: cells of the twisty path A, ``b`` those of the less tortuous path B; both 14 moves long.
CORRIDOR_SKETCH = (
    "###########",
    "#bbbbbbbbb#",
    "#b#######b#",
    "#b#######b#",
    "#S#######G#",
    "#aaa###aaa#",
    "###a###a###",
    "###aaaaa###",
    "###########",
)


def _sketch_cells(sketch, chars) -> list[tuple[int, int]]:
    """Cells (x, y) of a top-down sketch holding one of ``chars``."""
    ny = len(sketch)
    return [(x, ny - 1 - r) for r, row in enumerate(sketch) for x, ch in enumerate(row) if ch in chars]


def corridor_paths() -> dict[str, list[tuple[int, int]]]:
    """Path A and path B of :data:`CORRIDOR_SKETCH`, each from ``S`` to ``G``, in order."""
    (start,), (goal,) = _sketch_cells(CORRIDOR_SKETCH, "S"), _sketch_cells(CORRIDOR_SKETCH, "G")
    out = {}
    for letter in "ab":
        free = set(_sketch_cells(CORRIDOR_SKETCH, letter)) | {goal}
        path = [start]
        while path[-1] != goal:
            x, y = path[-1]
            (nxt,) = [c for c in ((x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1)) if c in free and c not in path]
            path.append(nxt)
        out[letter.upper()] = path
    return out


def corridor_scene() -> dict:
    blocked = occupancy_from_rows([row.replace("a", ".").replace("b", ".").replace("S", ".").replace("G", ".")
                                   for row in CORRIDOR_SKETCH[::-1]]).T
    (start,), (goal,) = _sketch_cells(CORRIDOR_SKETCH, "S"), _sketch_cells(CORRIDOR_SKETCH, "G")
    rewards = np.zeros(blocked.shape)
    rewards[goal] = 1.0
    return {
        "format": "vantage.scene/1",
        "name": "paper-corridors",
        "description": "Fig. 1: two corridors of equal length to one viewpoint, 2 and 6 turns; "
                       "the less tortuous is less risky",
        "resolution": 0.5, "origin": [0.0, 0.0],
        "occupancy": occupancy_to_rows(blocked), "rewards": rewards.tolist(),
        "start": list(start), "connectivity": 4, "gamma": 0.9,
        # Every cell of a corridor one cell wide is one cell from a wall (the same proximity),
        # but a straight corridor sees farther along itself than a twisty one: visibility
        # off, the two paths have the same state risk and differ only in their turns.
        "risk": {"w_vis": 0.0},
    }


def _random_grid(rng: random.Random, n: int = 4) -> dict:
    blocked = np.zeros((n, n), bool)
    for _ in range(rng.randint(1, 2)):
        blocked[rng.randrange(n), rng.randrange(n)] = True
    blocked[0, 0] = False
    rewards = [[1.0 if rng.random() < 0.3 else 0.0 for _ in range(n)] for _ in range(n)]
    return {"format": "vantage.scene/1", "resolution": 1.0, "occupancy": occupancy_to_rows(blocked),
            "rewards": rewards, "start": [0, 0], "connectivity": 4, "gamma": 0.9}


def find_approx_gap(seeds=range(3000)) -> tuple[int, dict]:
    """The seed and scene of the most explainable random 4x4 grid (4-connected, start in
    a corner, one or two obstacles, rewards 0 or 1) where approx loses utility against
    the optimum in the paper's way (Fig. 2): the optimum ends at approx's goal, by a
    longer path that collects more reward, and approx misses it even when its lower stage
    scores every (cell, direction) label. Explainable: the fewest rewarding free cells,
    then the fewest obstacles, then the shortest optimum; the lowest seed on ties.
    About 20 s."""
    from planner import Problem, get_planner
    from planner.scene import scene_from_dict

    best = None
    for seed in seeds:
        data = _random_grid(random.Random(seed))
        scene = scene_from_dict(data)
        problem = Problem(scene)
        approx = get_planner("approx-python").solve(problem)
        every_label = get_planner("approx-python", all_labels=True).solve(problem)
        exact = get_planner("bruteforce").solve(problem)
        if not (exact.utility > every_label.utility * (1 + 1e-9) and approx.cells[-1] == exact.cells[-1]
                and len(exact.cells) > len(approx.cells)):
            continue
        rewarding = int(((scene.viewpoint_quality > 0) & ~scene.blocked).sum())
        key = (rewarding, int(scene.blocked.sum()), len(exact.cells), seed)
        if best is None or key < best[0]:
            best = (key, data)
    if best is None:
        raise RuntimeError("no grid where approx differs from the optimum among the seeds searched")
    seed, data = best[0][-1], best[1]
    return seed, data


def approx_gap_scene(seeds=range(3000)) -> dict:
    seed, data = find_approx_gap(seeds)
    return {
        "format": "vantage.scene/1",
        "name": "paper-approx-gap",
        "description": f"Fig. 2: a 4x4 grid where approx (Alg. 2+3) misses the optimum that exact finds "
                       f"(seed {seed} of make_paper_scenes)",
        **{k: v for k, v in data.items() if k != "format"},
    }


def narrow_pass_scene(demo: dict) -> dict:
    return {**demo, "name": "paper-narrow-pass",
            "description": "Fig. 5, Sec. V: the best viewpoint lies behind a narrow pass that the greedy path "
                           "takes and the plan avoids (demo-2d's map)"}


def main(argv=None) -> int:
    folder = Path(argv[0]) if argv else SCENES_DIR
    demo = json.loads((folder / "demo-2d.json").read_text())
    for scene in (corridor_scene(), approx_gap_scene(), narrow_pass_scene(demo)):
        path = folder / f"{scene['name']}.json"
        path.write_text(json.dumps(scene, indent=1) + "\n")
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
