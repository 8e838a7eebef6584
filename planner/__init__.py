"""Vantage's planner: pure algorithms on arrays, no I/O.

>>> from planner import scene_from_dict, plan_scene
>>> scene = scene_from_dict({"format": "vantage.scene/1", "resolution": 1.0,
...     "occupancy": ["...", "...", "..."], "start": [0, 0], "connectivity": 4,
...     "rewards": [[0, 0, 0], [0, 0, 0], [0, 0, 1]]})
>>> plan_scene(scene, "approx").cells[-1]
(2, 2)
"""

# Nothing heavy is imported until it is used (a command line's --help must not load numba
# or scipy): each public name is loaded from its module at first access (PEP 562), and the
# built-in planners register themselves when get_planner or planner_names first needs them.
_EXPORTS = {
    "PLANNERS": "base", "BUILTIN": "names", "Plan": "base", "Planner": "base", "Problem": "base",
    "get_planner": "base", "planner_names": "base", "plan_scene": "base", "greedy_plan": "greedy",
    "InfeasiblePath": "errors", "PlanningError": "errors", "SceneError": "errors", "VantageError": "errors",
    "Evaluation": "risk", "RiskModel": "risk", "Poi": "scene", "Scene": "scene", "TetherSpec": "scene",
    "scene_from_dict": "scene", "scene_to_dict": "scene",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))
