"""The greedy choice the paper warns about: the best single viewpoint, reached by the
least risky path the approximate planner knows, regardless of what the risk buys.

Shown beside a plan so an operator can see what the plan gave up (reward) and what it
avoided (risk).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .base import Plan, Problem, get_planner

__all__ = ["greedy_plan"]


def greedy_plan(problem: Problem, engine: str | None = None) -> Plan | None:
    """The approx planner's minimum-risk path to the highest-reward cell, scored on the
    real rewards; ``None`` when no cell has a reward or the best one is unreachable.
    ``engine`` is approx's (``auto``, ``compiled`` or ``python``: the same path; default
    approx's own).

    With a reward of 1 at the best cell and 0 elsewhere, every candidate of approx's
    lower stage other than the paths through that cell scores 0, and the path that ends
    there has the least risk and the least discount of those that pass it; so approx
    returns exactly the minimum-risk path to it.
    """
    q = problem.rewards
    if q.size == 0 or q.max() <= 0:
        return None
    best = int(np.argmax(q))
    one_hot = np.zeros(problem.scene.shape)
    one_hot.flat[best] = 1.0
    target_scene = dataclasses.replace(problem.scene, rewards=one_hot, poi=None)
    target = Problem(target_scene, risk_model=problem.risk_model)
    plan = get_planner("approx", **({} if engine is None else {"engine": engine})).solve(target)
    vertices = [problem.grid.index(c) for c in plan.cells]
    if vertices[-1] != best:
        return None
    return problem.plan_from_vertices(vertices, "greedy", {"target": list(problem.grid.cell(best))})
