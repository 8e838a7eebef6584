"""The fuzzy combination of the risk (``risk.combination = "fuzzy"``): membership
functions per path element, then a zero-order Sugeno rule base over the integrated
state risk S and the path risk P. docs/risk-model.md ("fuzzy") has the rule table, the
defaults, why Sugeno, and the proof that the risk never decreases along a path.

Everything is scalar arithmetic on a parameter tuple (:func:`pack`) so that
:mod:`planner.fast_kernels` can repeat it operation by operation (its ``_membership``
and ``_fuzzy_combine`` are copies of :func:`membership` and :func:`combine`, tested
bitwise equal). :func:`combine_array` is the same formula on numpy arrays, for the
exact planner's bounds.

The formula, with the cumulative memberships ``A1 = [S is at least medium]``,
``A2 = [S is at least high]`` (and ``B1``, ``B2`` for P), each a ramp that never
decreases::

    risk = floor + a1 A1 + a2 A2 + b1 B1 + b2 B2
                 + d11 A1 B1 + d12 A1 B2 + d21 A2 B1 + d22 A2 B2

with ``a``, ``b`` the rule table's first differences and ``d`` its mixed second
differences, all >= 0 (the checks of :meth:`planner.config.RiskConfig.validate`). For
S up to ``fuzzy_state_high`` this is exactly the Sugeno system's weighted average
``sum_ij mu_i(S) nu_j(P) z_ij`` (the memberships are a Ruspini partition, so the firing
strengths add up to 1); beyond it A2 keeps rising (the last interval's rate), so
exposure never stops costing.
"""

from __future__ import annotations

import numpy as np

__all__ = ["ELEMENT_FIELDS", "MEMBERSHIP", "PARAMS", "pack", "rule_table", "membership", "membership_array",
           "combine", "combine_array", "terms"]

#: Built-in path element -> (RiskConfig field prefix, how its measure is scaled):
#: "m" the measure as is, "max_length" divided by the tether's maximum length.
ELEMENT_FIELDS = {
    "turns": ("fuzzy_turns", None),
    "length": ("fuzzy_length", None),
    "tether_length": ("fuzzy_tlen", "max_length"),
    "tether_contacts": ("fuzzy_tcp", None),
}

#: Index of each built-in element's (lo, hi) pair in the packed parameters.
MEMBERSHIP = {"turns": 0, "length": 2, "tether_length": 4, "tether_contacts": 6}

#: Layout of :func:`pack`'s tuple (20 floats).
PARAMS = ("turns_lo", "turns_hi", "length_lo", "length_hi", "tlen_lo", "tlen_hi", "tcp_lo", "tcp_hi",
          "s_mid", "s_high", "p_mid", "floor", "a1", "a2", "b1", "b2", "d11", "d12", "d21", "d22")


def rule_table(p) -> list[list[float]]:
    """The consequents z[i][j] (risk) of the nine rules "IF S is A_i AND P is B_j", i, j
    in low, medium, high: the output term of rank i + j (none, low, medium, high, very
    high), plus the floor."""
    out = (0.0, p.fuzzy_low, p.fuzzy_medium, p.fuzzy_high, p.fuzzy_very_high)
    return [[p.risk_floor + out[i + j] for j in range(3)] for i in range(3)]


def pack(p) -> tuple:
    """The parameters of a resolved :class:`planner.config.RiskConfig` in the layout
    :data:`PARAMS`: the memberships' breakpoints, the input terms' peaks, and the rule
    table's differences (each clamped at 0 against rounding; validation has checked them
    on the fields)."""
    z = rule_table(p)
    f = p.risk_floor
    a1, a2 = z[1][0] - z[0][0], z[2][0] - z[1][0]
    b1, b2 = z[0][1] - z[0][0], z[0][2] - z[0][1]
    d = [[max(0.0, z[i][j] - z[i - 1][j] - z[i][j - 1] + z[i - 1][j - 1]) for j in (1, 2)] for i in (1, 2)]
    return (float(p.fuzzy_turns_lo), float(p.fuzzy_turns_hi), float(p.fuzzy_length_lo), float(p.fuzzy_length_hi),
            float(p.fuzzy_tlen_lo), float(p.fuzzy_tlen_hi), float(p.fuzzy_tcp_lo), float(p.fuzzy_tcp_hi),
            float(p.fuzzy_state_mid), float(p.fuzzy_state_high), float(p.fuzzy_path_mid), float(f),
            max(0.0, a1), max(0.0, a2), max(0.0, b1), max(0.0, b2), d[0][0], d[0][1], d[1][0], d[1][1])


def membership(x: float, lo: float, hi: float) -> float:
    """The shoulder membership "risky": 0 up to ``lo``, linear to 1 at ``hi``, 1 beyond;
    never decreasing in ``x`` (each operation is monotone)."""
    return min(1.0, max(0.0, (x - lo) / (hi - lo)))


def _ramps(S, P, fz):
    a1 = min(1.0, S / fz[8])
    a2 = max(0.0, (S - fz[8]) / (fz[9] - fz[8]))
    b1 = min(1.0, max(0.0, P / fz[10]))
    b2 = min(1.0, max(0.0, (P - fz[10]) / (1.0 - fz[10])))
    return a1, a2, b1, b2


def combine(S: float, P: float, fz: tuple) -> float:
    """The fuzzy risk of integrated state risk ``S`` (risk-cells, >= 0) and path risk
    ``P`` (in [0, 1]): the formula of the module docstring, in this order of operations
    (:mod:`planner.fast_kernels` repeats it)."""
    A1, A2, B1, B2 = _ramps(S, P, fz)
    r = fz[11] + fz[12] * A1 + fz[13] * A2 + fz[14] * B1 + fz[15] * B2
    return r + (fz[16] * (A1 * B1) + fz[17] * (A1 * B2) + fz[18] * (A2 * B1) + fz[19] * (A2 * B2))


def terms(S: float, P: float, fz: tuple) -> tuple[float, float, float]:
    """(state's own terms, path's own terms, interaction) of :func:`combine`; the total is
    the floor plus the three. The breakdown gives each side its own terms and half of the
    interaction: the Shapley values of the two-input game (A and B are 0 at 0)."""
    A1, A2, B1, B2 = _ramps(S, P, fz)
    own_state = fz[12] * A1 + fz[13] * A2
    own_path = fz[14] * B1 + fz[15] * B2
    both = fz[16] * (A1 * B1) + fz[17] * (A1 * B2) + fz[18] * (A2 * B1) + fz[19] * (A2 * B2)
    return own_state, own_path, both


def combine_array(S, P, fz):
    """:func:`combine` on numpy arrays (broadcast), for the exact planner's bounds."""
    S = np.asarray(S, dtype=np.float64)
    P = np.asarray(P, dtype=np.float64)
    A1 = np.minimum(1.0, S / fz[8])
    A2 = np.maximum(0.0, (S - fz[8]) / (fz[9] - fz[8]))
    B1 = np.minimum(1.0, np.maximum(0.0, P / fz[10]))
    B2 = np.minimum(1.0, np.maximum(0.0, (P - fz[10]) / (1.0 - fz[10])))
    r = fz[11] + fz[12] * A1 + fz[13] * A2 + fz[14] * B1 + fz[15] * B2
    return r + (fz[16] * (A1 * B1) + fz[17] * (A1 * B2) + fz[18] * (A2 * B1) + fz[19] * (A2 * B2))


def membership_array(x, lo, hi):
    """:func:`membership` on numpy arrays."""
    return np.minimum(1.0, np.maximum(0.0, (np.asarray(x, dtype=np.float64) - lo) / (hi - lo)))
