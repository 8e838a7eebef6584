"""The exact planner's bounds, old ("basic") against new ("paired"), in the same run:
nodes, seconds and proofs on the issue-14 cases. Each instance is solved with both bounds
back to back (the same load on the machine), ``--repeats`` times, and the median time kept.

    python -m bench.exact_bounds [--cases 8x8-g1,12x12-8c,demo-2d] [--time-limit 20] [--repeats 1]
"""

from __future__ import annotations

import argparse
import statistics
import time

from bench.scenes import grid_scene
from mission.scenes import load_scene
from planner import Problem, get_planner


def _cases(names, seeds):
    out = {}
    if "8x8-g1" in names:
        out["8x8-g1"] = [grid_scene((8, 8), 4, obstacles=0.1, seed=k, gamma=1.0, start="random") for k in seeds]
    if "12x12-8c" in names:
        out["12x12-8c"] = [grid_scene((12, 12), 8, obstacles=0.1, seed=k, gamma=0.9, start="random") for k in seeds]
    if "demo-2d" in names:
        out["demo-2d"] = [load_scene("demo-2d")]
    return out


def run(names, time_limit, repeats, seeds, log=print):
    rows = []
    for case, scenes in _cases(names, seeds).items():
        for i, scene in enumerate(scenes):
            problem = Problem(scene)
            get_planner("approx").solve(problem)  # warm the shared arrays and the seed's kernels
            for bound in ("basic", "paired"):
                times, plan = [], None
                for _ in range(repeats):
                    t0 = time.perf_counter()
                    plan = get_planner("exact", bound=bound, time_limit=time_limit).solve(problem)
                    times.append(time.perf_counter() - t0)
                st = plan.stats
                row = dict(case=case, instance=i, bound=bound, time_s=statistics.median(times), nodes=st["nodes"],
                           proven=st["proven"], gap=st["gap"], utility=plan.utility, root_bound=st["root_bound"])
                rows.append(row)
                log(f"{case:9s} #{i} {bound:6s} {row['time_s']:8.3f} s {row['nodes']:8d} nodes "
                    f"proven={row['proven']!s:5s} gap={row['gap']:.4f} utility={row['utility']:.6f} "
                    f"root_bound={row['root_bound']:.4f}")
    return rows


def summary(rows):
    lines = ["| case | bound | proven | mean s | median s | max s | mean nodes | mean gap |",
             "|---|---|---|---|---|---|---|---|"]
    for case in dict.fromkeys(r["case"] for r in rows):
        for bound in ("basic", "paired"):
            rs = [r for r in rows if r["case"] == case and r["bound"] == bound]
            ts = [r["time_s"] for r in rs]
            nodes = statistics.fmean(r["nodes"] for r in rs)
            gap = statistics.fmean(r["gap"] for r in rs)
            proven = sum(r["proven"] for r in rs)
            lines.append(f"| {case} | {bound} | {proven}/{len(rs)} | {statistics.fmean(ts):.3f} | "
                         f"{statistics.median(ts):.3f} | {max(ts):.3f} | {nodes:.0f} | {gap:.4f} |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="8x8-g1,12x12-8c,demo-2d")
    ap.add_argument("--time-limit", type=float, default=20.0)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--seeds", type=int, default=10)
    args = ap.parse_args(argv)
    rows = run(args.cases.split(","), args.time_limit, args.repeats, range(args.seeds))
    print(summary(rows))


if __name__ == "__main__":
    main()
