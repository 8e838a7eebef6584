"""The exact planner on issue 14's cases, its engines and bounds side by side in one run:
nodes, seconds, proofs and certified gaps. Each instance is solved by every (engine,
bound) back to back (the same load on the machine), ``--repeats`` times, the median
time kept; the Python engine with the paired bound is the baseline.

    python -m bench.exact_bounds [--cases 8x8-g1,12x12-8c,12x12-8c-tether,demo-2d,32x32-8c]
        [--engines python,compiled] [--bounds paired] [--aspiration on] [--seeds 10] [--time-limit S]
        [--repeats 1]

``--aspiration on,off`` runs each instance with and without the restarts against raised
targets (planner.bnb, "Aspiration") in the same run: the baseline of that change.

Without ``--time-limit`` every case has its own (:data:`TIME_LIMITS`: the issue's
targets, so a missed target shows as unproven).
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

from bench.scenes import grid_scene
from mission.scenes import load_scene
from planner import Problem, get_planner

#: Seconds per case when ``--time-limit`` is not given.
TIME_LIMITS = {"8x8-g1": 20.0, "12x12-8c": 10.0, "12x12-8c-tether": 20.0, "demo-2d": 10.0, "32x32-8c": 10.0}

#: Issue 14's targets, per case: (mean seconds at most, all proven), or None (report the gap).
TARGETS = {"8x8-g1": (2.0, True), "12x12-8c": (1.0, True), "12x12-8c-tether": (5.0, True),
           "demo-2d": (10.0, True), "32x32-8c": None}

CASES = tuple(TIME_LIMITS)


def _tether_12x12() -> float:
    """2/3 of the 12x12 grid's diagonal, metres (the benchmark's 1 m cells)."""
    return 2.0 / 3.0 * math.hypot(12.0, 12.0)


def _cases(names, seeds):
    out = {}
    if "8x8-g1" in names:
        out["8x8-g1"] = [grid_scene((8, 8), 4, obstacles=0.1, seed=k, gamma=1.0, start="random") for k in seeds]
    if "12x12-8c" in names:
        out["12x12-8c"] = [grid_scene((12, 12), 8, obstacles=0.1, seed=k, gamma=0.9, start="random") for k in seeds]
    if "12x12-8c-tether" in names:
        out["12x12-8c-tether"] = [grid_scene((12, 12), 8, obstacles=0.1, seed=k, gamma=0.9, start="random",
                                             tether=_tether_12x12()) for k in seeds]
    if "demo-2d" in names:
        out["demo-2d"] = [load_scene("demo-2d")]
    if "32x32-8c" in names:
        out["32x32-8c"] = [grid_scene((32, 32), 8, obstacles=0.1, seed=k, gamma=0.9, start="random")
                           for k in list(seeds)[:3]]
    unknown = set(names) - set(CASES)
    if unknown:
        raise SystemExit(f"bench.exact_bounds: unknown case {sorted(unknown)[0]!r} (cases: {', '.join(CASES)})")
    return out


def run(names, time_limit, repeats, seeds, engines=("python", "compiled"), bounds=("paired",), aspiration=("on",),
        log=print):
    rows = []
    for case, scenes in _cases(names, seeds).items():
        limit = time_limit if time_limit is not None else TIME_LIMITS[case]
        for i, scene in enumerate(scenes):
            problem = Problem(scene)
            get_planner("approx").solve(problem)  # warm the shared arrays and the seed's kernels
            for engine in engines:
                if engine == "compiled":  # load the kernels (the cache): not part of a search's time
                    get_planner("exact", engine="compiled", node_limit=1).solve(problem)
                for bound in bounds:
                    for asp in aspiration:
                        times, plan = [], None
                        for _ in range(repeats):
                            t0 = time.perf_counter()
                            plan = get_planner("exact", engine=engine, bound=bound, time_limit=limit,
                                               aspiration=asp == "on").solve(problem)
                            times.append(time.perf_counter() - t0)
                        st = plan.stats
                        row = dict(case=case, instance=i, engine=engine, bound=bound, aspiration=asp, time_limit=limit,
                                   time_s=statistics.median(times), nodes=st["nodes"], proven=st["proven"],
                                   gap=st["gap"], utility=plan.utility, upper_bound=st["upper_bound"],
                                   root_bound=st["root_bound"])
                        rows.append(row)
                        log(f"{case:15s} #{i} {engine:8s} {bound:6s} asp={asp:3s} {row['time_s']:8.3f} s "
                            f"{row['nodes']:9d} nodes proven={row['proven']!s:5s} gap={row['gap']:.4f} "
                            f"utility={row['utility']:.6f} upper={row['upper_bound']:.4f} "
                            f"root_bound={row['root_bound']:.4f}")
    return rows


def summary(rows):
    lines = ["| case | engine | bound | aspiration | limit s | proven | mean s | median s | max s | mean nodes "
             "| nodes/s | mean gap | target | holds |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for case in dict.fromkeys(r["case"] for r in rows):
        for engine, bound, asp in dict.fromkeys((r["engine"], r["bound"], r["aspiration"]) for r in rows
                                                if r["case"] == case):
            rs = [r for r in rows if r["case"] == case and r["engine"] == engine and r["bound"] == bound
                  and r["aspiration"] == asp]
            ts = [r["time_s"] for r in rs]
            mean = statistics.fmean(ts)
            nodes = statistics.fmean(r["nodes"] for r in rs)
            rate = sum(r["nodes"] for r in rs) / max(1e-9, sum(ts))
            gap = statistics.fmean(r["gap"] for r in rs)
            proven = sum(r["proven"] for r in rs)
            target = TARGETS.get(case)
            if target is None:
                want, holds = "report the gap", "-"
            else:
                want = f"mean < {target[0]:g} s, all proven"
                holds = "yes" if proven == len(rs) and mean < target[0] else "NO"
            lines.append(f"| {case} | {engine} | {bound} | {asp} | {rs[0]['time_limit']:g} | {proven}/{len(rs)} "
                         f"| {mean:.3f} "
                         f"| {statistics.median(ts):.3f} | {max(ts):.3f} | {nodes:.0f} | {rate:.0f} | {gap:.4f} "
                         f"| {want} | {holds} |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--engines", default="python,compiled")
    ap.add_argument("--bounds", default="paired")
    ap.add_argument("--aspiration", default="on", help="on, off, or on,off (both in the same run)")
    ap.add_argument("--time-limit", type=float, default=None, help="seconds per search (default: per case)")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--seeds", type=int, default=10)
    args = ap.parse_args(argv)
    rows = run(args.cases.split(","), args.time_limit, args.repeats, range(args.seeds),
               engines=tuple(args.engines.split(",")), bounds=tuple(args.bounds.split(",")),
               aspiration=tuple(args.aspiration.split(",")))
    print(summary(rows))


if __name__ == "__main__":
    main()
