"""Regenerate docs/paper.md and its pictures: python -m mission.data.make_paper_doc

For each of the paper's figures bundled as a scene (mission/data/make_paper_scenes.py) the
page quotes the paper's claim, shows the map (an SVG made by :func:`mission.export.plan_svg`,
the code behind ``vantage plan --export FILE.svg``) and what Vantage computes: the numbers
that ``vantage plan`` prints, from the same planners and the same formatting (without the
``stats`` line, whose timings change from run to run). tests/mission/test_paper_doc.py
regenerates everything and fails if a file differs: after a change to the risk model or a
planner, run this command and commit what it writes.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np

from mission.data.make_paper_scenes import corridor_paths
from mission.export import plan_svg
from mission.render import format_plan, render_map
from mission.scenes import load_scene
from planner import Problem, get_planner, greedy_plan
from planner.risk import RiskModel

__all__ = ["COMMAND", "ROOT", "render", "main"]

COMMAND = "python -m mission.data.make_paper_doc"
ROOT = Path(__file__).resolve().parents[2]


def _plan(name: str, problem: Problem, **options):
    """A plan as ``vantage plan -a NAME`` makes it (approx with the CLI's engine choice,
    which gives bitwise the same plan compiled or not)."""
    if name == "approx":
        options.setdefault("engine", "auto")
    return get_planner(name, **options).solve(problem)


def _card(scene, plan, command: str) -> list[str]:
    """The output of ``vantage plan`` as a fenced block, the stats line left out."""
    text = render_map(scene, plan) + "\n" + format_plan(scene, plan)
    lines = [line for line in text.splitlines() if not line.startswith("stats ")]
    return ["```", f"$ {command}", *lines, "```"]


def _turns(cells) -> int:
    moves = [tuple(np.subtract(b, a)) for a, b in zip(cells[:-1], cells[1:])]
    return sum(1 for m, n in zip(moves[:-1], moves[1:]) if m != n)


def _contribution(evaluation, element: str) -> float:
    return sum(r["contribution"] for r in evaluation.breakdown if r["element"] == element)


def _path_part(evaluation) -> float:
    return sum(r["contribution"] for r in evaluation.breakdown if r["kind"] == "path")


def _cells(cells) -> str:
    return " ".join(f"({', '.join(map(str, c))})" for c in cells)


def _corridors(out: dict) -> list[str]:
    scene = load_scene("paper-corridors")
    problem = Problem(scene)
    rm = problem.risk_model
    paths = corridor_paths()
    ev = {k: rm.evaluate(p) for k, p in paths.items()}
    states_only = RiskModel(dataclasses.replace(scene, risk=dataclasses.replace(scene.risk, w_path=0.0)))
    ev0 = {k: states_only.evaluate(p) for k, p in paths.items()}
    plans = {name: _plan(name, problem) for name in ("approx", "exact", "bruteforce")}
    chosen = {name: next(k for k, p in paths.items() if [tuple(c) for c in plan.cells] == p)
              for name, plan in plans.items()}
    twisty = problem.plan_from_vertices([problem.grid.index(c) for c in paths["A"]], "path A")
    out["docs/paper-corridors.svg"] = plan_svg(scene, plans["approx"], greedy=twisty, risk_model=rm,
                                               greedy_label="path A: 6 turns")
    rows = ["| path | moves | length | turns | state risk S | path risk (contribution) | risk | risk, states only |",
            "|---|---|---|---|---|---|---|---|"]
    for k in ("A", "B"):
        e, p = ev[k], paths[k]
        length = next(r["value"] for r in e.breakdown if r["element"] == "length")
        rows.append(f"| {k} | {len(p) - 1} | {length:g} m | {_turns(p)} | {_contribution(e, 'state'):.4f} | "
                    f"{_path_part(e):.4f} | {e.risk:.4f} | {ev0[k].risk:.4f} |")
    p = scene.risk_params
    extra = _turns(paths["A"]) - _turns(paths["B"])
    return [
        "## Fig. 1: the twisty corridor (`paper-corridors`)",
        "",
        "**The paper** (Sec. III): \"Path A goes through a series of safe states [...] However, taking six "
        "turns entails taking extra risk [...] Only considering safer states will prefer path A while only "
        "considering safer path will prefer path B. [...] both types of risk need to be considered\"; and "
        "(Sec. II) \"Assuming risk as a function of only state neglects those risk elements caused by the "
        "execution of an entire path [...], such as path tortuosity\".",
        "",
        "**The scene.** Two corridors one cell wide (0.5 m cells, 4-connected) lead from the start S to the "
        "one rewarding cell G, each 14 moves long: path B (north, east, south) turns twice, path A (the "
        "zig-zag to the south) six times. Every corridor cell is one cell from a wall, so proximity is the "
        "same along both; visibility is off in this scene (`\"risk\": {\"w_vis\": 0}`), because a straight "
        "corridor sees farther along itself than a twisty one and that would be a second difference. So the "
        "states are equally risky and only the path's tortuosity can tell the two apart.",
        "",
        "![paper-corridors: the plan (path B) and path A](paper-corridors.svg)",
        "",
        "**What Vantage computes** (`RiskModel.evaluate` of each path; the last column with the path "
        "term switched off, `w_path = 0`):",
        "",
        *rows,
        "",
        f"The difference is the {extra} extra turns: w_path x w_turn / (w_turn + w_len) x {extra} / turns_ref = "
        f"{p.w_path:g} x {p.w_turn / (p.w_turn + p.w_len):g} x {extra} / {p.turns_ref:g} = "
        f"{p.w_path * p.w_turn / (p.w_turn + p.w_len) * extra / p.turns_ref:.4f}, and the risks differ by "
        f"{ev['A'].risk - ev['B'].risk:.4f}. A model of state risk only rates the two paths the same; the "
        f"path term makes the less tortuous one the less risky. The path each planner chooses: "
        f"{', '.join(f'{name} {k}' for name, k in chosen.items())}.",
        "",
        *_card(scene, plans["approx"], "vantage plan paper-corridors"),
        "",
    ]


def _approx_gap(out: dict) -> list[str]:
    scene = load_scene("paper-approx-gap")
    problem = Problem(scene)
    approx, exact = _plan("approx", problem), _plan("exact", problem)
    every = _plan("approx", problem, all_labels=True)
    brute = _plan("bruteforce", problem)
    out["docs/paper-approx-gap.svg"] = plan_svg(scene, exact, greedy=approx, risk_model=problem.risk_model,
                                                greedy_label="approx: Alg. 2+3")
    q = scene.viewpoint_quality
    rewarding = [tuple(int(v) for v in c) for c in np.argwhere((q > 0) & ~scene.blocked)]
    detour = [c for c in exact.cells[:-1] if q[c] > 0]
    move = tuple(int(v) for v in np.subtract(exact.cells[-1], exact.cells[-2]))
    rows = ["| planner | path | reward | risk | utility |", "|---|---|---|---|---|"]
    for name, plan in (("approx", approx), ("approx --all-labels", every), ("exact", exact), ("bruteforce", brute)):
        rows.append(f"| {name} | {_cells(plan.cells)} | {plan.reward:.4f} | {plan.risk:.4f} | {plan.utility:.4f} |")
    return [
        "## Fig. 2: where the approximate algorithm is approximate (`paper-approx-gap`)",
        "",
        "**The paper** (Sec. IV-D): \"the final suboptimal path is found as the minimum-risk path to the same "
        "goal location as found by the exact algorithm, but the optimal path [...] is neglected by the "
        "approximate algorithm. [...] it is actually worth the extra risk caused by the extra tortuosity to "
        "collect more rewards along the path. But the approximate algorithm only looks at the ensemble of "
        "minimum-risk paths.\"",
        "",
        f"**The scene.** A 4x4 grid, 4-connected as in the paper's figure, 1 m cells, one obstacle, start "
        f"(0, 0) in a corner, reward 1 on the free cells {', '.join(map(str, rewarding))} and 0 elsewhere, "
        f"gamma {scene.gamma:g}. `python -m mission.data.make_paper_scenes` finds it by a seeded search over "
        "random 4x4 grids (the one with the fewest rewarding cells, then obstacles, where the optimum ends at "
        "approx's goal by a longer path and approx misses it even scoring every label); the picture shows "
        "exact's plan and, dashed, approx's.",
        "",
        "![paper-approx-gap: exact's plan and approx's](paper-approx-gap.svg)",
        "",
        "**What Vantage computes:**",
        "",
        *rows,
        "",
        f"Both paths end at {exact.cells[-1]} with the same last move {move}: they arrive in the same "
        f"(cell, direction) label of Alg. 2. The direct path reaches it with risk {approx.risk:.4f}, the "
        f"detour through {', '.join(map(str, detour))} with {exact.risk:.4f}; Alg. 2 keeps only the lower-risk "
        f"one in the label, so Alg. 3 never sees the detour, whose reward ({exact.reward:.4f} against "
        f"{approx.reward:.4f}) is worth its extra risk: utility {exact.utility:.4f} against "
        f"{approx.utility:.4f} ({100 * (exact.utility / approx.utility - 1):.1f}% better). Scoring every label "
        f"(`--all-labels`) does not help: the label the detour arrives in holds the direct path. The exact branch and "
        f"bound proves the optimum (proven: {exact.stats['proven']}) and agrees with the enumeration of "
        f"every simple path (`bruteforce`).",
        "",
        *_card(scene, approx, "vantage plan paper-approx-gap"),
        "",
        *_card(scene, exact, "vantage plan paper-approx-gap --algorithm exact"),
        "",
    ]


def _narrow(scene, cell) -> bool:
    def blocked(c):
        return not all(0 <= v < n for v, n in zip(c, scene.shape)) or bool(scene.blocked[c])
    x, y = cell
    return (blocked((x - 1, y)) and blocked((x + 1, y))) or (blocked((x, y - 1)) and blocked((x, y + 1)))


def _compare(mine: float, theirs: float, what: str) -> str:
    word = "less" if mine < theirs else "more" if mine > theirs else "the same"
    return f"{word} {what} ({mine:.4f} against {theirs:.4f})"


def _narrow_pass(out: dict) -> list[str]:
    scene = load_scene("paper-narrow-pass")
    problem = Problem(scene)
    plan = _plan("approx", problem)
    greedy = greedy_plan(problem)
    out["docs/paper-narrow-pass.svg"] = plan_svg(scene, plan, greedy=greedy, risk_model=problem.risk_model)
    pass_cells = [c for c in greedy.cells if _narrow(scene, c)]
    rows = ["| path | goal | cells | reward | risk | utility | state | turns | contacts | max tether |",
            "|---|---|---|---|---|---|---|---|---|---|"]
    for name, p in (("plan (approx)", plan), ("greedy", greedy)):
        e = p.evaluation
        tether = f"{max(e.tether_length):.3f} m" if e.tether_length else "-"
        contacts = max(e.contacts) if e.contacts else 0
        rows.append(f"| {name} | {p.cells[-1]} | {len(p.cells)} | {p.reward:.4f} | {p.risk:.4f} | "
                    f"{p.utility:.4f} | {_contribution(e, 'state'):.4f} | {len(e.turn_at)} | {contacts} | {tether} |")
    return [
        "## Fig. 5 and Sec. V: the narrow pass (`paper-narrow-pass`)",
        "",
        "**The paper** (Sec. V): \"the best viewpoint locates between two obstacles and the path leading to it "
        "goes through the narrow passage between one obstacle and the map boundary (also treated as obstacle) "
        "and contains tether contact, it does not worth to take the risk. Our risk-aware reward-maximizing "
        "planner [...] chooses the one with optimal utility among all minimum-risk paths\"; Fig. 5: \"The "
        "orange path only aims at the best rewarding state but faces large risk.\"",
        "",
        "**The scene.** The map of `demo-2d` (the demonstration's 4x4 m space, 0.25 m cells, three obstacles, "
        "the point of interest P facing north, a 6 m tether anchored at the start) under the figure's name. "
        "The greedy path (dashed) is the paper's orange path: the minimum-risk path to the single best "
        "viewpoint.",
        "",
        "![paper-narrow-pass: the plan and the greedy path](paper-narrow-pass.svg)",
        "",
        "**What Vantage computes:**",
        "",
        *rows,
        "",
        f"The greedy path reaches the best viewpoint {greedy.cells[-1]} through the pass one cell wide at "
        f"{', '.join(map(str, pass_cells))} (blocked on both sides), and its tether wraps up to "
        f"{max(greedy.evaluation.contacts)} contact points. The plan takes "
        f"{len([c for c in plan.cells if _narrow(scene, c)])} cells of a pass one cell wide, its tether "
        f"wraps up to {max(plan.evaluation.contacts)}, and it stops at {plan.cells[-1]}: "
        f"{_compare(plan.reward, greedy.reward, 'reward')}, {_compare(plan.risk, greedy.risk, 'risk')}, "
        f"{_compare(plan.utility, greedy.utility, 'utility')}.",
        "",
        *_card(scene, plan, "vantage plan paper-narrow-pass"),
        "",
    ]


def render() -> dict[str, str]:
    """Every generated file: path relative to the repository -> text."""
    out: dict[str, str] = {}
    sections = [*_corridors(out), *_approx_gap(out), *_narrow_pass(out)]
    head = [
        "# The paper's figures, reproduced",
        "",
        f"<!-- Generated by `{COMMAND}`; tests/mission/test_paper_doc.py checks it. Do not edit by hand. -->",
        "",
        "Xiao, Dufek and Murphy illustrate *Explicit-risk-aware Path Planning with Reward Maximization* with "
        "figures (numbered here as the paper's source numbers them) that exist only as prose and pictures. "
        "Vantage ships each as a scene (`vantage scenes` lists "
        "them; `python -m mission.data.make_paper_scenes` makes them), runs its planners on it, and "
        "tests/mission/test_paper_scenes.py holds each claim. Every number below is computed by the code "
        "(the risk model of docs/risk-model.md at its defaults unless a scene says otherwise), and this page "
        f"is regenerated by `{COMMAND}`: when the risk model or a planner changes, rerun it.",
        "",
        "The pictures are what `vantage plan SCENE --export FILE.svg` draws: the map top-down (reward as "
        "colour, obstacles dark), the plan, a second path dashed (the greedy path, or the path compared), the "
        "tether at the viewpoint, and the cumulative risk along both paths.",
        "",
    ]
    out["docs/paper.md"] = "\n".join(head + sections).rstrip("\n") + "\n"
    return out


def main(argv=None) -> int:
    for rel, text in render().items():
        path = ROOT / rel
        path.write_text(text)
        print(f"wrote {rel}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
