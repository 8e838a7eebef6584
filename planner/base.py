"""The planner interface: a registry of planners by name, the Problem they share and
the Plan they return.

A planner registers itself by subclassing :class:`Planner` with a ``name``
(``__init_subclass__`` puts it in :data:`PLANNERS`). The built-in planners live in modules
that load numba or scipy, so they are imported at first use: :func:`get_planner` and
:func:`planner_names` import them (:data:`BUILTIN` names them without importing, for a
command line's choices); ``PLANNERS`` holds every planner imported so far.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from functools import cached_property
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from .errors import PlanningError
from .names import BUILTIN

if TYPE_CHECKING:
    from .risk import RiskModel

__all__ = ["Problem", "Plan", "Planner", "PLANNERS", "BUILTIN", "get_planner", "planner_names", "plan_scene"]

PLANNERS: dict[str, type[Planner]] = {}


def _load_builtins() -> None:
    import importlib

    for module in sorted(set(BUILTIN.values())):
        importlib.import_module(f"{__package__}.{module}")


class Problem:
    """A scene prepared for search: graph arrays, rewards and the risk model.

    Build once per scene and reuse across planners; everything is computed lazily.
    """

    def __init__(self, scene, risk_model: RiskModel | None = None):
        self.scene = scene
        self._risk_model = risk_model

    @cached_property
    def risk_model(self) -> RiskModel:
        from .risk import RiskModel

        return self._risk_model or RiskModel(self.scene)

    @cached_property
    def grid(self):
        return self.scene.grid

    @cached_property
    def neighbours(self) -> np.ndarray:
        return self.grid.neighbours

    @cached_property
    def rewards(self) -> np.ndarray:
        """Viewpoint quality per vertex (flat)."""
        return self.scene.viewpoint_quality.ravel().astype(np.float64)

    @cached_property
    def start(self) -> int:
        return self.grid.index(self.scene.start)

    @property
    def gamma(self) -> float:
        return float(self.scene.gamma)

    def plan_from_vertices(self, vertices, algorithm: str, stats: dict | None = None) -> Plan:
        """Evaluate a vertex path from scratch and wrap it as a :class:`Plan`."""
        cells = [self.grid.cell(v) for v in vertices]
        evaluation = self.risk_model.evaluate(cells)
        from .reward import discounted_reward

        reward = discounted_reward(self.rewards[list(vertices)], self.gamma)
        points = np.array([self.scene.cell_to_world(c) for c in cells])
        return Plan(
            cells=cells,
            points=points,
            reward=reward,
            risk=evaluation.risk,
            utility=reward / evaluation.risk,
            breakdown=evaluation.breakdown,
            algorithm=algorithm,
            stats=dict(stats or {}),
            evaluation=evaluation,
            tether=self._tether_summary(evaluation),
        )

    def _tether_summary(self, evaluation) -> dict | None:
        """:attr:`Plan.tether` of an evaluated path (None without a tether)."""
        model = self.risk_model.tether_model
        if model is None:
            return None
        kind = model.bound_kind
        out = {"length_bound": [float(x) for x in evaluation.tether_bound],
               "length_estimate": [float(x) for x in evaluation.tether_length],
               "max_length": float(self.risk_model.tether.max_length), "bound": kind,
               "reserve": float(evaluation.tether_reserve)}
        if kind == "route":
            out["way_home"] = [float(x) for x in evaluation.tether_way_home]
            out["home_bound"] = [float(x) for x in evaluation.tether_home_bound]
        return out


@dataclass
class Plan:
    """A planned path and why it was chosen.

    Attributes
    ----------
    cells : list of tuple of int
        The path from the start, cell indices.
    points : ndarray, shape (n, ndim)
        World positions (ENU, metres) of the cells' centres.
    reward, risk, utility : float
        Discounted reward, total risk, and their ratio.
    breakdown : list of dict
        Per-element risk (see :class:`planner.risk.Evaluation`).
    algorithm : str
    stats : dict
        Planner statistics (times in seconds, counts).
    tether : dict or None
        With a tether: ``length_bound`` and ``length_estimate``, metres at every cell of
        the path, and ``max_length``. The bound is never shorter than the real tether and is
        what ``max_length`` is checked against; the estimate is what the tether risk
        elements and the breakdown use. ``bound`` says what the bound is: ``"exact"`` (2-D:
        both are the taut string's length), ``"extruded"`` (a 3-D world extruded along an
        axis: the bound is the exact length, the estimate the cell rule) or ``"route"`` (3-D:
        the laid polyline plus the route flown; docs/risk-model.md, "3-D: the bound").
        ``reserve`` is the way home the vehicle owed at the start (the scene's
        ``tether.reserve``, metres; 0 unless ``bound`` is ``"route"``). With ``"route"``,
        where coming back along the path lengthens the bound by the way home, also
        ``way_home`` (metres at every cell: ``reserve`` plus the path flown to it) and
        ``home_bound`` (the bound once flown home from there, ``length_bound + way_home``):
        what ``max_length`` is checked against; otherwise ``length_bound`` is.
    """

    cells: list
    points: np.ndarray
    reward: float
    risk: float
    utility: float
    breakdown: list
    algorithm: str
    stats: dict = field(default_factory=dict)
    evaluation: object = None
    tether: dict | None = None

    @property
    def goal(self) -> tuple:
        return self.cells[-1]

    def to_dict(self) -> dict:
        """JSON-ready summary: path, numbers, breakdown, stats (and ``tether``, :attr:`tether`,
        when the plan has one)."""
        out = {
            "path": [list(c) for c in self.cells],
            "points": [[float(x) for x in p] for p in self.points],
            "reward": float(self.reward),
            "risk": float(self.risk),
            "utility": float(self.utility),
            "risk_breakdown": [
                {k: (float(v) if isinstance(v, (int, float, np.floating)) and not isinstance(v, bool) else v)
                 for k, v in row.items()}
                for row in self.breakdown
            ],
            "algorithm": self.algorithm,
            "stats": {k: _jsonable(v) for k, v in self.stats.items()},
        }
        if self.tether is not None:
            out["tether"] = {k: (list(v) if isinstance(v, (list, tuple)) else v) for k, v in self.tether.items()}
        return out


def _jsonable(v):
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (np.floating,)):
        return float(v)
    return v


class Planner:
    """Base of every planner. Subclasses set ``name`` and implement :meth:`solve`.

    Options are keyword arguments of the constructor; unknown ones raise
    :class:`PlanningError`.
    """

    name: ClassVar[str] = ""
    summary: ClassVar[str] = ""
    options: ClassVar[dict] = {}

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if cls.name:
            PLANNERS[cls.name] = cls

    def __init__(self, **options):
        unknown = set(options) - set(self.options)
        if unknown:
            known = ", ".join(sorted(self.options)) or "none"
            raise PlanningError(f"planner {self.name!r} has no option {sorted(unknown)[0]!r} (options: {known})")
        self.config = {**self.options, **options}
        if "engine" in self.options and "engine" not in options and os.environ.get(ENGINE_ENV):
            self.config["engine"] = os.environ[ENGINE_ENV]  # a deployment's (or a test tier's) default

    def solve(self, problem: Problem) -> Plan:
        raise NotImplementedError


#: Environment variable naming the engine approx and exact use when a caller names none
#: (``compiled``, ``auto`` or ``python``; unset: each planner's own default, compiled for
#: approx, auto for exact): ``python`` never loads numba, for a machine that cannot compile.
ENGINE_ENV = "VANTAGE_ENGINE"


def planner_names() -> list[str]:
    """Every registered planner's name (the built-ins imported first)."""
    _load_builtins()
    return sorted(PLANNERS)


def get_planner(name: str, **options) -> Planner:
    """A planner instance by registered name."""
    if name not in PLANNERS:
        _load_builtins()
    if name not in PLANNERS:
        raise PlanningError(f"unknown algorithm {name!r}; known: {', '.join(sorted(PLANNERS))}")
    return PLANNERS[name](**options)


def plan_scene(scene, algorithm: str = "approx", problem: Problem | None = None, **options) -> Plan:
    """Plan the maximum-utility path of a scene with the named algorithm."""
    planner = get_planner(algorithm, **options)
    return planner.solve(problem or Problem(scene))
