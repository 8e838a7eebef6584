"""Explicit risk of a whole path: state elements integrated along it, path elements
evaluated on it, combined by a strategy. See docs/risk-model.md for every formula.

A risk element is one small class. State elements map each cell to [0, 1] on their
own (:class:`StateElement`); path elements carry a small state along the path and
report a value in [0, 1] that never decreases as the path grows (:class:`PathElement`).
A path element declares ``markov = True`` when its state is a function of the search
label (vertex, incoming direction) plus running scalars, which the fast planners rely
on; tether elements need the contact-point stack and are not Markov.

:class:`RiskModel` binds the elements to a scene. Its incremental evaluator
(:meth:`RiskModel.start`, :meth:`RiskModel.extend`) is what the searches use;
:meth:`RiskModel.evaluate` recomputes a whole path independently, and the two agree
exactly (the same floating-point operations in the same order).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from . import fuzzy
from .errors import InfeasiblePath
from .tether import TetherModel

__all__ = [
    "StateElement",
    "PathElement",
    "Proximity",
    "Visibility",
    "Altitude",
    "Turns",
    "Length",
    "TetherLength",
    "TetherContacts",
    "Label",
    "Evaluation",
    "RiskModel",
    "STATE_ELEMENTS",
    "PATH_ELEMENTS",
]

STATE_ELEMENTS: dict[str, type[StateElement]] = {}
PATH_ELEMENTS: dict[str, type[PathElement]] = {}


# -- state elements ------------------------------------------------------------------------


class StateElement:
    """A risk in [0, 1] that is a function of the cell alone.

    Subclasses set ``name`` (registry key) and ``weight`` (the RiskConfig field that
    weighs it in the state risk) and implement :meth:`compute`.
    """

    name: ClassVar[str] = ""
    weight: ClassVar[str] = ""

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if cls.name:
            STATE_ELEMENTS[cls.name] = cls

    def compute(self, scene, params) -> np.ndarray:
        """Risk per cell, shape ``scene.shape``; blocked cells may hold anything."""
        raise NotImplementedError


def obstacle_distance(blocked: np.ndarray, resolution: float) -> np.ndarray:
    """Euclidean distance (metres) from each cell centre to the nearest blocked cell's
    centre, the space outside the grid counting as blocked."""
    padded = np.pad(~blocked, 1, constant_values=False)
    if padded.size * max(padded.shape) <= _SMALL_EDT:
        dist = _edt_small(padded)
    else:
        from scipy import ndimage  # 0.15-0.2 s to import: only for the maps that need it

        dist = ndimage.distance_transform_edt(padded)
    core = tuple(slice(1, n + 1) for n in blocked.shape)
    return dist[core] * resolution


#: Largest ``cells x longest side`` done by :func:`_edt_small` (its work and memory).
_SMALL_EDT = 4_000_000


def _edt_small(mask: np.ndarray) -> np.ndarray:
    """scipy.ndimage.distance_transform_edt of ``mask`` (distance from each True cell to
    the nearest False one), exactly: the squared distance is separable, so one min-plus
    pass per axis, ``g'[i] = min_j g[j] + (i - j)^2``, done by broadcasting. Every value
    is an integer below 2**53 until the square root, so the result is bitwise scipy's.
    O(cells x side) time and memory: for small maps, where importing scipy would cost
    more than the transform."""
    big = float(sum(n * n for n in mask.shape)) + 1.0  # more than any squared distance
    g = np.where(mask, big, 0.0)
    for axis in range(mask.ndim):
        n = mask.shape[axis]
        idx = np.arange(n, dtype=np.float64)
        sq = (idx[:, None] - idx[None, :]) ** 2  # (i, j)
        moved = np.moveaxis(g, axis, -1)  # (..., j)
        g = np.moveaxis((moved[..., None, :] + sq).min(axis=-1), -1, axis)
    return np.sqrt(g)


def free_view_length(blocked: np.ndarray, resolution: float, cap: float) -> np.ndarray:
    """Mean over the 8 (2-D) or 26 (3-D) directions of the free run length (metres)
    from each cell: steps of ``resolution * |dir|`` until the next cell is blocked or
    outside the grid, each ray capped at ``cap``."""
    from .grid import move_set

    ndim = blocked.ndim
    dirs = move_set(ndim, 8 if ndim == 2 else 26)
    free = ~blocked
    total = np.zeros(blocked.shape)
    for m in dirs:
        step = resolution * float(np.sqrt((m * m).sum()))
        n_max = int(math.ceil(cap / step)) + 1
        pad = n_max + 1
        padded = np.pad(free, pad, constant_values=False)
        alive = np.ones(blocked.shape, dtype=bool)
        run = np.zeros(blocked.shape)
        for k in range(1, n_max + 1):
            sl = tuple(slice(pad + k * int(m[a]), pad + k * int(m[a]) + blocked.shape[a]) for a in range(ndim))
            alive &= padded[sl]
            run += alive
        total += np.minimum(run * step, cap)
    return total / len(dirs)


class Proximity(StateElement):
    """``clip((d_safe - d) / (d_safe - d_min), 0, 1)`` with ``d`` the distance to the
    nearest obstacle (metres)."""

    name = "proximity"
    weight = "w_prox"

    def compute(self, scene, params):
        d = obstacle_distance(scene.blocked, scene.resolution)
        return np.clip((params.d_safe - d) / (params.d_safe - params.d_min), 0.0, 1.0)


class Visibility(StateElement):
    """``clip((v_good - V) / (v_good - v_poor), 0, 1)`` with ``V`` the mean free view
    length (metres); low visibility means clutter close by in many directions."""

    name = "visibility"
    weight = "w_vis"

    def compute(self, scene, params):
        v = free_view_length(scene.blocked, scene.resolution, params.v_good)
        return np.clip((params.v_good - v) / (params.v_good - params.v_poor), 0.0, 1.0)


def vertical_clearance(scene) -> np.ndarray:
    """Clearance (metres) from each cell's centre to the floor and to the ceiling, the
    smaller of the two.

    3-D: the floor under a cell is the top face of the nearest blocked cell below it in
    its column, or the grid's bottom face; the ceiling the bottom face of the nearest
    blocked cell above it, or the grid's top face (the space outside the grid counts as
    blocked, as everywhere). 2-D: the scene flies at ``scene.altitude`` metres above the
    map origin, the ground, under no known ceiling, so every cell's clearance is that."""
    if scene.ndim == 2:
        return np.full(scene.shape, float(scene.altitude))
    blocked = scene.blocked
    nz = blocked.shape[2]
    below = np.empty(blocked.shape)  # cells from the centre down to the floor's face
    last = np.full(blocked.shape[:2], -1.0)
    for k in range(nz):
        below[:, :, k] = k - last - 0.5
        last = np.where(blocked[:, :, k], float(k), last)
    above = np.empty(blocked.shape)
    last = np.full(blocked.shape[:2], float(nz))
    for k in range(nz - 1, -1, -1):
        above[:, :, k] = last - k - 0.5
        last = np.where(blocked[:, :, k], float(k), last)
    return np.minimum(below, above) * scene.resolution


class Altitude(StateElement):
    """``clip((alt_safe - h) / (alt_safe - alt_min), 0, 1)`` with ``h`` the clearance
    (metres) to the floor or the ceiling, whichever is closer
    (:func:`vertical_clearance`). Off unless ``w_alt`` > 0."""

    name = "altitude"
    weight = "w_alt"

    def compute(self, scene, params):
        h = vertical_clearance(scene)
        return np.clip((params.alt_safe - h) / (params.alt_safe - params.alt_min), 0.0, 1.0)


# -- path elements --------------------------------------------------------------------------


@dataclass(frozen=True)
class StepContext:
    """What a path element sees of one step ``u -> v`` along direction ``d``."""

    u: int
    v: int
    d: int
    step_cells: float
    stack: tuple | None
    tether_length: float


class PathElement:
    """A path risk in [0, 1], non-decreasing as the path grows.

    Subclasses set ``name``, ``weight`` (RiskConfig field), ``markov`` and
    ``needs_tether`` and implement :meth:`initial`, :meth:`step`, :meth:`measure` and
    :meth:`risk`. States must be immutable (tuples or numbers): labels share them.
    """

    name: ClassVar[str] = ""
    weight: ClassVar[str] = ""
    markov: ClassVar[bool] = True
    needs_tether: ClassVar[bool] = False
    unit: ClassVar[str] = ""

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if cls.name:
            PATH_ELEMENTS[cls.name] = cls

    def __init__(self, model: RiskModel):
        self.model = model
        self.params = model.params

    def initial(self, start: int, stack, tether_length: float):
        raise NotImplementedError

    def step(self, state, ctx: StepContext):
        raise NotImplementedError

    def measure(self, state) -> float:
        """The element's raw value (turns, metres, contacts)."""
        raise NotImplementedError

    def risk(self, state) -> float:
        raise NotImplementedError


class Turns(PathElement):
    """``min(1, T / turns_ref)``, T = number of direction changes."""

    name = "turns"
    weight = "w_turn"
    unit = "turns"

    def initial(self, start, stack, tether_length):
        return (0, -1)

    def step(self, state, ctx):
        turns, last = state
        return (turns + (1 if last >= 0 and ctx.d != last else 0), ctx.d)

    def measure(self, state):
        return float(state[0])

    def risk(self, state):
        return min(1.0, state[0] / self.params.turns_ref)


class Length(PathElement):
    """``min(1, L / length_ref)``, L = path length in metres."""

    name = "length"
    weight = "w_len"
    unit = "m"

    def initial(self, start, stack, tether_length):
        return 0.0

    def step(self, state, ctx):
        return state + ctx.step_cells

    def measure(self, state):
        return state * self.model.resolution

    def risk(self, state):
        return min(1.0, state * self.model.resolution / self.params.length_ref)


class TetherLength(PathElement):
    """``min(1, max_i length_i / max_length)``: the longest the tether gets."""

    name = "tether_length"
    weight = "w_tlen"
    markov = False
    needs_tether = True
    unit = "m"

    def initial(self, start, stack, tether_length):
        return tether_length

    def step(self, state, ctx):
        return max(state, ctx.tether_length)

    def measure(self, state):
        return state

    def risk(self, state):
        return min(1.0, state / self.model.tether.max_length)


class TetherContacts(PathElement):
    """``min(1, max_i contacts_i / contacts_ref)``: the most contact points at once."""

    name = "tether_contacts"
    weight = "w_tcp"
    markov = False
    needs_tether = True
    unit = "contacts"

    def initial(self, start, stack, tether_length):
        return len(stack) - 1

    def step(self, state, ctx):
        return max(state, len(ctx.stack) - 1)

    def measure(self, state):
        return float(state)

    def risk(self, state):
        return min(1.0, state / self.params.contacts_ref)


# -- the model -------------------------------------------------------------------------------

#: The built-in path elements (exact classes): only these have fuzzy membership fields.
_BUILTIN_PATH = (Turns, Length, TetherLength, TetherContacts)

#: Elements active by default, in breakdown order.
DEFAULT_STATE_ELEMENTS = ("proximity", "visibility", "altitude")
DEFAULT_PATH_ELEMENTS = ("turns", "length", "tether_length", "tether_contacts")
#: The breakdown rows of the tether elements carry this ``note`` in 3-D, where their tether
#: is the rule with contacts at the vehicle's cells: usually longer than the real string,
#: but not always; ``max_length`` is checked with the bound, which is never shorter
#: (docs/risk-model.md, "3-D: the bound").
TETHER_3D_NOTE = "3-D tether: estimate; limit checked with bound"


@dataclass(frozen=True)
class Label:
    """The incremental evaluator's state at the end of a partial path.

    ``state_acc`` is the integrated state risk S (weighted, fuzzy) or the log-survival of the
    state hazards (probabilistic); ``elements`` holds each path element's state. With a
    tether, ``stack`` and ``tether_length`` are the estimate (exact in 2-D),
    ``tether_bound`` the bound (metres) and ``bound`` its state
    (:class:`planner.tether.BoundState`; None in 2-D, where the bound is the length);
    ``home_bound`` what is checked against ``max_length``: the bound once the vehicle has
    flown back home along the path (:meth:`planner.tether.TetherModel.home_bound`; the
    bound itself in 2-D and in an extruded world).
    """

    vertex: int
    direction: int
    state_acc: float
    elements: tuple
    stack: tuple | None
    tether_length: float
    tether_bound: float = 0.0
    bound: tuple | None = None
    home_bound: float = 0.0


@dataclass
class Evaluation:
    """The risk of one path, explained.

    Attributes
    ----------
    risk : float
        Total risk.
    breakdown : list of dict
        One entry per component: ``element``, ``kind`` (state, path, floor), ``value``
        (raw measure with ``unit``), ``risk`` (the element's [0, 1] level) and
        ``contribution`` (its share of the total; the shares add up to ``risk``).
    state_risk : list of float
        r_state of each cell of the path.
    turn_at : list of int
        Path indices where a turn happens.
    tether_length, contacts : list
        Tether length (metres) and contact count at each path index (tethered scenes): in
        3-D the estimate's (the cell rule), exact in 2-D.
    tether_bound : list
        The bound on the tether's length at each path index, metres (tethered scenes):
        never shorter than the real string (2-D: ``tether_length``).
    tether_home_bound : list
        At each path index, the bound once the vehicle has flown home from there back along
        the path and the scene's ``tether.reserve``, metres (tethered scenes): what
        ``max_length`` is checked against (:meth:`planner.tether.TetherModel.home_bound`;
        ``tether_bound`` in 2-D and in an extruded world, which need no budget).
    tether_way_home : list
        At each path index, the way home budgeted, metres: the reserve plus the path flown
        so far (``tether_home_bound - tether_bound`` but computed on its own; zeros in 2-D
        and in an extruded world).
    tether_reserve : float
        The way home owed from the path's first cell that the check budgets, metres (0 in
        2-D and in an extruded world).
    """

    risk: float
    breakdown: list
    state_risk: list = field(default_factory=list)
    turn_at: list = field(default_factory=list)
    tether_length: list = field(default_factory=list)
    contacts: list = field(default_factory=list)
    tether_bound: list = field(default_factory=list)
    tether_home_bound: list = field(default_factory=list)
    tether_way_home: list = field(default_factory=list)
    tether_reserve: float = 0.0


class RiskModel:
    """The risk model of one scene: per-cell state risk, path elements, combination.

    Parameters
    ----------
    scene : planner.scene.Scene
    state_elements, path_elements : sequence of str, optional
        Names of the active elements (registered in :data:`STATE_ELEMENTS`,
        :data:`PATH_ELEMENTS`). Tether elements are dropped when the scene has no tether.
    """

    def __init__(self, scene, state_elements=DEFAULT_STATE_ELEMENTS, path_elements=DEFAULT_PATH_ELEMENTS):
        self.scene = scene
        self.grid = scene.grid
        self.params = scene.risk_params
        self.resolution = float(scene.resolution)
        self.combination = self.params.combination
        self.tether = scene.tether
        self.tether_model = None
        if scene.tether is not None:
            self.tether_model = TetherModel.for_scene(scene)
        # state risk per cell
        # an element of weight 0 is off: not computed, and the state risk bitwise what it
        # is without it (altitude is off by default)
        self.state_elements = [STATE_ELEMENTS[n]() for n in state_elements
                               if getattr(self.params, STATE_ELEMENTS[n].weight) > 0]
        self.state_levels = {e.name: e.compute(scene, self.params) for e in self.state_elements}
        weights = [getattr(self.params, e.weight) for e in self.state_elements]
        wsum = sum(weights)
        r = np.zeros(scene.shape)
        if wsum > 0:
            for e, w in zip(self.state_elements, weights):
                r = r + w * self.state_levels[e.name]
            r = r / wsum
        r[scene.blocked] = 1.0
        self.state_risk = np.clip(r, 0.0, 1.0)
        self.state_risk_flat = self.state_risk.ravel().copy()
        hazard = self.params.state_hazard
        self.log_survival_flat = np.log1p(-hazard * self.state_risk_flat)
        # path elements
        self.path_elements = [
            PATH_ELEMENTS[n](self) for n in path_elements
            if not (PATH_ELEMENTS[n].needs_tether and self.tether is None)
        ]
        self.path_weights = [getattr(self.params, e.weight) for e in self.path_elements]
        self.path_weight_sum = sum(self.path_weights)
        self.markov = all(e.markov for e in self.path_elements)
        self.move_lengths = self.grid.move_lengths
        # fuzzy: the packed rule parameters, and per path element its membership function's
        # (lo, hi, divisor of the measure), None for an element that is not a built-in (its
        # own level is its membership)
        self.fuzzy = None
        self.fuzzy_memberships = []
        if self.combination == "fuzzy":
            self.fuzzy = fuzzy.pack(self.params)
            for e in self.path_elements:
                spec = fuzzy.ELEMENT_FIELDS.get(e.name) if type(e) in _BUILTIN_PATH else None
                if spec is None:
                    self.fuzzy_memberships.append(None)
                    continue
                prefix, scale = spec
                divisor = float(self.tether.max_length) if scale == "max_length" else None
                self.fuzzy_memberships.append((getattr(self.params, prefix + "_lo"),
                                               getattr(self.params, prefix + "_hi"), divisor))

    # -- incremental evaluator -------------------------------------------------------
    def start(self, vertex: int | None = None) -> Label:
        """The label of the unit path at ``vertex`` (default: the scene's start)."""
        if vertex is None:
            vertex = self.grid.index(self.scene.start)
        stack, tlen, tbound, bound, home = None, 0.0, 0.0, None, 0.0
        if self.tether_model is not None:
            tm = self.tether_model
            at_start = vertex == self.grid.index(self.scene.start)
            contacts = [tm.index(c) for c in self.tether.contacts] if at_start else []
            stack = tm.initial(vertex, contacts)
            tlen = tbound = home = tm.length(stack, vertex)
            if not tm.exact:
                laid = [tm.index(c) for c in self.tether.bound_polyline] if at_start else []
                bound = tm.bound_initial(vertex, laid, self.tether.reserve if at_start else 0.0)
                tbound = tm.bound_length(bound, stack, vertex)
                home = tm.home_bound(bound, tbound)
        if self.combination != "probabilistic":
            acc = float(self.state_risk_flat[vertex])
        else:
            acc = float(self.log_survival_flat[vertex])
        elements = tuple(e.initial(vertex, stack, tlen) for e in self.path_elements)
        return Label(vertex, -1, acc, elements, stack, tlen, tbound, bound, home)

    def extend(self, label: Label, v: int, d: int) -> Label | None:
        """The label after one more legal move ``d`` to vertex ``v``; ``None`` when the
        tether could not come home within its maximum length by its bound (2-D: the exact
        length; 3-D: :meth:`planner.tether.TetherModel.home_bound`, the bound with the way
        back along the path and the reserve where the bound is the route)."""
        step = float(self.move_lengths[d])
        stack, tlen, tbound, bound, home = label.stack, 0.0, 0.0, None, 0.0
        tm = self.tether_model
        if tm is not None:
            stack = tm.step(stack, label.vertex, v)
            tlen = tbound = home = tm.length(stack, v)
            if not tm.exact:
                bound = tm.bound_step(label.bound, label.vertex, v, step)
                tbound = tm.bound_length(bound, stack, v)
                home = tm.home_bound(bound, tbound)
            if home > self.tether.max_length + 1e-9:
                return None
        if self.combination != "probabilistic":
            acc = label.state_acc + float(self.state_risk_flat[v]) * step
        else:
            acc = label.state_acc + step * float(self.log_survival_flat[v])
        ctx = StepContext(label.vertex, v, d, step, stack, tlen)
        elements = tuple(e.step(s, ctx) for e, s in zip(self.path_elements, label.elements))
        return Label(v, d, acc, elements, stack, tlen, tbound, bound, home)

    def path_levels(self, label: Label) -> list[float]:
        """Each path element's level in [0, 1]: its own normalisation, or with the fuzzy
        combination its membership function of its measure."""
        if self.fuzzy is None:
            return [e.risk(s) for e, s in zip(self.path_elements, label.elements)]
        out = []
        for e, s, spec in zip(self.path_elements, label.elements, self.fuzzy_memberships):
            if spec is None:
                out.append(e.risk(s))
                continue
            lo, hi, divisor = spec  # fuzzy_level, inlined: this is the searches' hot path
            x = e.measure(s) if divisor is None else e.measure(s) / divisor
            out.append(min(1.0, max(0.0, (x - lo) / (hi - lo))))
        return out

    def fuzzy_level(self, k: int, measure: float, own_level: float) -> float:
        """The fuzzy membership of path element ``k`` at ``measure`` (its unit); an element
        without a membership function of its own keeps ``own_level``."""
        spec = self.fuzzy_memberships[k]
        if spec is None:
            return own_level
        lo, hi, divisor = spec
        x = measure if divisor is None else measure / divisor
        return fuzzy.membership(x, lo, hi)

    def risk(self, label: Label) -> float:
        """Total risk of the path ending in ``label``."""
        return self._combine(label.state_acc, self.path_levels(label))

    def _path_mean(self, levels: list[float]) -> float:
        """r_path (weighted) or P (fuzzy): the weighted mean of the levels."""
        if self.path_weight_sum > 0:
            return sum(w * r for w, r in zip(self.path_weights, levels)) / self.path_weight_sum
        return 0.0

    def _combine(self, state_acc: float, levels: list[float]) -> float:
        p = self.params
        if self.fuzzy is not None:
            return fuzzy.combine(state_acc, self._path_mean(levels), self.fuzzy)
        if self.combination == "weighted":
            r_path = 0.0
            if self.path_weight_sum > 0:
                r_path = sum(w * r for w, r in zip(self.path_weights, levels)) / self.path_weight_sum
            return p.w_state * state_acc + p.w_path * r_path + p.risk_floor
        survival = (1.0 - p.risk_floor) * math.exp(state_acc)
        for w, r in zip(self.path_weights, levels):
            share = w / self.path_weight_sum if self.path_weight_sum > 0 else 0.0
            survival *= 1.0 - p.path_hazard * share * r
        return 1.0 - survival

    def breakdown(self, label: Label) -> list[dict]:
        """Per-component explanation of :meth:`risk` (see :class:`Evaluation`)."""
        measures = [e.measure(s) for e, s in zip(self.path_elements, label.elements)]
        return self._rows(label.state_acc, self.path_levels(label), measures)

    def _rows(self, state_acc: float, levels: list[float], measures: list[float]) -> list[dict]:
        p = self.params
        total = self._combine(state_acc, levels)
        rows = []
        shares = [w / self.path_weight_sum if self.path_weight_sum > 0 else 0.0 for w in self.path_weights]
        if self.fuzzy is not None:
            # Shapley values of the two inputs: each its own terms and half the interaction;
            # the path's share split among the elements by their share of P
            own_state, own_path, both = fuzzy.terms(state_acc, self._path_mean(levels), self.fuzzy)
            rows.append(dict(element="state", kind="state", value=state_acc, unit="risk-cells",
                             risk=state_acc, contribution=own_state + 0.5 * both))
            path_part = own_path + 0.5 * both
            weighted_levels = [w * r for w, r in zip(self.path_weights, levels)]
            level_sum = sum(weighted_levels)
            for e, m, wl, r in zip(self.path_elements, measures, weighted_levels, levels):
                rows.append(dict(element=e.name, kind="path", value=m, unit=e.unit, risk=r,
                                 contribution=path_part * wl / level_sum if level_sum > 0 else 0.0))
        elif self.combination == "weighted":
            rows.append(dict(element="state", kind="state", value=state_acc, unit="risk-cells",
                             risk=state_acc, contribution=p.w_state * state_acc))
            for e, m, share, r in zip(self.path_elements, measures, shares, levels):
                rows.append(dict(element=e.name, kind="path", value=m, unit=e.unit,
                                 risk=r, contribution=p.w_path * share * r))
        else:
            # Attribute the excess over the floor by each factor's -log survival.
            factors = [("state", "state", -state_acc, 1.0 - math.exp(state_acc), state_acc, "log-survival")]
            for e, m, share, r in zip(self.path_elements, measures, shares, levels):
                prob = p.path_hazard * share * r
                factors.append((e.name, "path", -math.log1p(-prob), prob, m, e.unit))
            excess = total - p.risk_floor
            weight_total = sum(f[2] for f in factors)
            for name, kind, lw, prob, value, unit in factors:
                contribution = excess * lw / weight_total if weight_total > 0 else 0.0
                rows.append(dict(element=name, kind=kind, value=value, unit=unit, risk=prob,
                                 contribution=contribution))
        rows.append(dict(element="floor", kind="floor", value=p.risk_floor, unit="-",
                         risk=p.risk_floor, contribution=p.risk_floor))
        if self.tether_model is not None and self.tether_model.ndim == 3:
            for row in rows:
                if row["element"] in (TetherLength.name, TetherContacts.name):
                    row["note"] = TETHER_3D_NOTE
        return rows

    def cumulative_risk(self, path) -> list[float]:
        """The total risk of every prefix of a path of cells (``[0]`` the start alone,
        ``[-1]`` the whole path, equal to :meth:`evaluate`'s ``risk``), stepped with the
        incremental evaluator: the risk a vehicle has taken on when it reaches each cell.

        Raises
        ------
        InfeasiblePath
            As :meth:`evaluate` does (illegal move, revisit, tether too long).
        """
        ids = self.check_path(path)
        label = self.start(ids[0])
        out = [self.risk(label)]
        for k, (a, b) in enumerate(zip(ids[:-1], ids[1:]), start=1):
            d = self.grid.move_index(np.subtract(self.grid.cell(b), self.grid.cell(a)))
            label = self.extend(label, b, d)
            if label is None:
                tm = self.tether_model
                what = {"exact": "the tether", "extruded": "the tether's bound"}.get(
                    tm.bound_kind, "the tether's bound with the way home")
                raise InfeasiblePath(f"{what} would be beyond its maximum of {self.tether.max_length} m "
                                     f"at path[{k}] = {list(self.grid.cell(b))}")
            out.append(self.risk(label))
        return out

    # -- whole-path evaluation -----------------------------------------------------------
    def check_path(self, path) -> list[int]:
        """Vertex ids of a path of cells; raise :class:`InfeasiblePath` if it is not a
        simple sequence of legal moves from a free cell."""
        grid = self.grid
        cells = [tuple(int(c) for c in cell) for cell in path]
        if not cells:
            raise InfeasiblePath("a path has at least one cell")
        for k, cell in enumerate(cells):
            if grid.is_blocked(cell):
                raise InfeasiblePath(f"path[{k}] = {list(cell)} is blocked or outside the grid")
        for k in range(1, len(cells)):
            if not grid.legal_step(cells[k - 1], cells[k]):
                raise InfeasiblePath(f"path[{k - 1}] -> path[{k}] ({list(cells[k - 1])} -> {list(cells[k])}) "
                                     "is not one legal move")
        if len(set(cells)) != len(cells):
            raise InfeasiblePath("the path visits a cell twice; paths must be simple")
        return [grid.index(c) for c in cells]

    def evaluate(self, path) -> Evaluation:
        """Risk of a whole path of cells, recomputed from scratch.

        Raises
        ------
        InfeasiblePath
            An illegal move, a revisit, or the tether over its maximum length.
        """
        ids = self.check_path(path)
        grid = self.grid
        p = self.params
        r_state = [float(self.state_risk_flat[v]) for v in ids]
        dirs = [grid.move_index(np.subtract(grid.cell(b), grid.cell(a))) for a, b in zip(ids[:-1], ids[1:])]
        steps = [float(self.move_lengths[d]) for d in dirs]
        if self.combination != "probabilistic":
            acc = r_state[0]
            for r, s in zip(r_state[1:], steps):
                acc = acc + r * s
        else:
            acc = float(self.log_survival_flat[ids[0]])
            for v, s in zip(ids[1:], steps):
                acc = acc + s * float(self.log_survival_flat[v])
        turn_at = [k + 1 for k in range(1, len(dirs)) if dirs[k] != dirs[k - 1]]
        length_cells = 0.0
        for s in steps:
            length_cells = length_cells + s
        measures = {"turns": float(len(turn_at)), "length": length_cells * self.resolution}
        levels_by_name = {
            "turns": min(1.0, len(turn_at) / p.turns_ref),
            "length": min(1.0, length_cells * self.resolution / p.length_ref),
        }
        lengths, contacts, bounds, homes, ways, reserve = [], [], [], [], [], 0.0
        if self.tether_model is not None:
            tm = self.tether_model
            at_start = ids[0] == grid.index(self.scene.start)
            given = [tm.index(c) for c in self.tether.contacts] if at_start else []
            laid = [tm.index(c) for c in self.tether.bound_polyline] if at_start else []
            budget = tm.bound_kind == "route"  # the way home is budgeted
            reserve = float(self.tether.reserve) if at_start and budget else 0.0
            replay = tm.replay(ids, given, flat=True, bound_contacts=laid, reserve=reserve)
            lengths, contacts, bounds = list(replay.lengths), list(replay.counts), list(replay.bounds)
            homes, ways = list(replay.home_bounds), list(replay.ways_home)
            over = [k for k, x in enumerate(homes) if x > self.tether.max_length + 1e-9]
            if over:
                k = over[0]
                where = list(grid.cell(ids[k]))
                if budget:
                    what = (f"the tether's bound with the way home would be {homes[k]:.3f} m (bound "
                            f"{bounds[k]:.3f} m + way home {ways[k]:.3f} m)")
                else:
                    what = "the tether" if tm.exact else "the tether's bound"
                    what = f"{what} would be {bounds[k]:.3f} m"
                raise InfeasiblePath(f"{what} at path[{k}] = {where}, beyond its maximum of {self.tether.max_length} m")
            measures["tether_length"] = max(lengths)
            measures["tether_contacts"] = float(max(contacts))
            levels_by_name["tether_length"] = min(1.0, max(lengths) / self.tether.max_length)
            levels_by_name["tether_contacts"] = min(1.0, max(contacts) / p.contacts_ref)
        # Elements outside the built-in set are evaluated by folding their own steps.
        custom = None
        if any(e.name not in levels_by_name for e in self.path_elements):
            custom = self.start(ids[0])
            for v, d in zip(ids[1:], dirs):
                custom = self.extend(custom, v, d)
        levels, values = [], []
        for k, e in enumerate(self.path_elements):
            if e.name in levels_by_name:
                level, value = levels_by_name[e.name], measures[e.name]
            else:
                level, value = e.risk(custom.elements[k]), e.measure(custom.elements[k])
            if self.fuzzy is not None:
                level = self.fuzzy_level(k, value, level)
            levels.append(level)
            values.append(value)
        total = self._combine(acc, levels)
        return Evaluation(total, self._rows(acc, levels, values), r_state, turn_at, lengths, contacts, bounds, homes,
                          ways, reserve)
