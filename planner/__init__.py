"""Vantage's planner: pure algorithms on arrays, no I/O.

>>> from planner import scene_from_dict, plan_scene
>>> scene = scene_from_dict({"format": "vantage.scene/1", "resolution": 1.0,
...     "occupancy": ["...", "...", "..."], "start": [0, 0], "connectivity": 4,
...     "rewards": [[0, 0, 0], [0, 0, 0], [0, 0, 1]]})
>>> plan_scene(scene, "approx").cells[-1]
(2, 2)
"""

# The built-in planners register themselves by name in PLANNERS when imported (each
# subclasses base.Planner), so importing the package registers them all.
from . import approx, bnb, bruteforce  # noqa: F401
from .base import PLANNERS, Plan, Planner, Problem, get_planner, plan_scene
from .errors import InfeasiblePath, PlanningError, SceneError, VantageError
from .greedy import greedy_plan
from .risk import Evaluation, RiskModel
from .scene import Poi, Scene, TetherSpec, scene_from_dict, scene_to_dict

__all__ = [
    "PLANNERS", "Plan", "Planner", "Problem", "get_planner", "plan_scene", "greedy_plan",
    "InfeasiblePath", "PlanningError", "SceneError", "VantageError",
    "Evaluation", "RiskModel", "Poi", "Scene", "TetherSpec", "scene_from_dict", "scene_to_dict",
]
