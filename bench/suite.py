"""The benchmark suite of issue 3: the cases, their baselines and targets, the table.

Every timed number is the median of several runs; every ratio is to a baseline measured
in the same run, on the same machine, at the same moment. The first call of a compiled
kernel in the process is reported on its own (it loads numba's on-disk cache, or
compiles on a fresh machine); the cold compile on an empty cache is measured in a
subprocess by the full run.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

from planner import Problem, get_planner

from .counting import count_simple_paths_fast
from .scenes import grid_scene

__all__ = ["SIZES", "run", "format_table", "machine_info"]

#: Sizes and repetitions per mode. "tiny" exists for the test suite (structure only).
SIZES = {
    "full": dict(repeats=5, approx_2d=(100, 100), approx_3d=(48, 48, 16), tether_m=30.0,
                 exact=((6, 6), (7, 7), (8, 8)), exact_instances=10, exact_time_limit=20.0,
                 quality=((5, 5), (6, 6), (7, 7), (8, 8)), quality_instances=10,
                 count_limit=200_000_000, count_shape=(5, 5), compile_check=True),
    "quick": dict(repeats=3, approx_2d=(100, 100), approx_3d=(48, 48, 16), tether_m=30.0,
                  exact=((6, 6), (7, 7), (8, 8)), exact_instances=10, exact_time_limit=3.0,
                  quality=((5, 5), (6, 6)), quality_instances=3,
                  count_limit=20_000_000, count_shape=(5, 5), compile_check=False),
    "tiny": dict(repeats=2, approx_2d=(12, 12), approx_3d=(6, 6, 4), tether_m=6.0,
                 exact=((3, 3), (4, 4)), exact_instances=2, exact_time_limit=2.0,
                 quality=((3, 3),), quality_instances=2,
                 count_limit=1_000_000, count_shape=(3, 3), compile_check=False),
}

#: Targets of issue 3.
TARGETS = {"approx-2d": 3.0, "approx-2d-tether": 10.0, "approx-3d": 3.0, "approx-3d-seconds": 3.0,
           "exact-6x6-mean-s": 0.1, "exact-8x8-mean-s": 1.0}


def machine_info() -> dict:
    """Cores, platform and the versions that matter for the numbers."""
    import networkx
    import numba
    import scipy

    return {"cores": os.cpu_count(), "platform": platform.platform(), "processor": platform.processor(),
            "python": platform.python_version(), "numpy": np.__version__, "scipy": scipy.__version__,
            "numba": numba.__version__, "networkx": networkx.__version__}


def _times(fn, repeats):
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def _approx_case(name, scene, baseline_problem, repeats, target_ratio, seconds_target=None):
    """Time approx on ``scene`` and the baseline, scipy's Dijkstra on the expanded
    (vertex, direction) graph of ``baseline_problem`` (the same scene without tether)
    with the same additive weights. Runs alternate, so both see the same machine load;
    the graph is built once, outside the timing (its build time is reported)."""
    from scipy.sparse.csgraph import dijkstra

    from planner import fast_kernels
    from planner.fast import expanded_graph

    problem = Problem(scene)
    problem.risk_model, problem.neighbours  # noqa: B018  (scene preparation is not the search)
    kernel = fast_kernels._search_tethered if scene.tether is not None else fast_kernels._search_free
    misses = dict(kernel.stats.cache_misses)
    planner = get_planner("approx")
    t0 = time.perf_counter()
    plan = planner.solve(problem)
    first = time.perf_counter() - t0
    compiled = dict(kernel.stats.cache_misses) != misses
    t0 = time.perf_counter()
    graph, source, _ = expanded_graph(baseline_problem)
    build = time.perf_counter() - t0
    times, base = [], []
    for _ in range(repeats):
        times += _times(lambda: planner.solve(problem), 1)
        base += _times(lambda: dijkstra(graph, directed=True, indices=source, return_predecessors=True), 1)
    median, base_median = statistics.median(times), statistics.median(base)
    ratio = median / base_median
    holds = ratio <= target_ratio and (seconds_target is None or median < seconds_target)
    target = f"<= {target_ratio:g}x baseline" + (f" and < {seconds_target:g} s" if seconds_target else "")
    return {"case": name, "shape": list(scene.shape), "connectivity": scene.connectivity,
            "tether": scene.tether is not None, "median_s": median, "times_s": times, "first_call_s": first,
            "first_call_compiled": bool(compiled), "labels": plan.stats["labels"],
            "relaxations": plan.stats["relaxations"], "engine": plan.stats["engine"],
            "baseline": "scipy.sparse.csgraph.dijkstra on the expanded (vertex, direction) graph",
            "baseline_median_s": base_median, "baseline_times_s": base, "baseline_build_s": build,
            "baseline_nodes": graph.shape[0], "baseline_edges": int(graph.nnz), "ratio": ratio,
            "target": target, "holds": bool(holds)}


def _approx_cases(sizes, log):
    repeats = sizes["repeats"]
    out = []
    s2 = sizes["approx_2d"]
    plain = grid_scene(s2, 8, obstacles=0.1, seed=1, resolution=0.5)
    base2 = Problem(plain)
    log(f"approx {s2[0]}x{s2[1]} 8-conn ...")
    out.append(_approx_case("approx-2d", plain, base2, repeats, TARGETS["approx-2d"]))
    log("approx with tether ...")
    tethered = grid_scene(s2, 8, obstacles=0.1, seed=1, resolution=0.5, tether=sizes["tether_m"])
    out.append(_approx_case("approx-2d-tether", tethered, base2, repeats, TARGETS["approx-2d-tether"]))
    s3 = sizes["approx_3d"]
    log(f"approx {'x'.join(map(str, s3))} 26-conn ...")
    cube = grid_scene(s3, 26, obstacles=0.1, seed=1, resolution=0.5)
    out.append(_approx_case("approx-3d", cube, Problem(cube), repeats, TARGETS["approx-3d"],
                            TARGETS["approx-3d-seconds"]))
    return out


def _exact_planner(time_limit, engine=None):
    """The registered "exact" planner, bounded: by time where it supports it, else by
    the number of paths it may evaluate; in ``engine`` where it has engines."""
    get_planner("approx")  # load the built-in planners
    opts = type(get_planner("exact")).options
    extra = {"engine": engine} if engine is not None and "engine" in opts else {}
    if "time_limit" in opts:
        return get_planner("exact", time_limit=time_limit, **extra)
    if "max_paths" in opts:
        return get_planner("exact", max_paths=2_000_000)
    return get_planner("exact")


def _exact_instances(shape, n, gamma, seed0=0):
    return [grid_scene(shape, 4, obstacles=0.1, seed=seed0 + k, gamma=gamma, start="random") for k in range(n)]


def _exact_cases(sizes, log):
    import scipy.signal  # noqa: F401  exact imports it on its first solve (kept out of `import planner`): not timed

    out = []
    # the compiled engine (compiled on a cold cache by the untimed first call below), and the
    # baseline in the same run: the Python reference engine (where the planner has engines)
    planner = _exact_planner(sizes["exact_time_limit"], engine="compiled")
    baseline = _exact_planner(sizes["exact_time_limit"], engine="python")
    has_engines = "engine" in planner.config
    for shape in sizes["exact"]:
        log(f"exact {shape[0]}x{shape[1]} ...")
        times, nodes, proven, counts, complete, base_times, engines = [], [], [], [], [], [], set()
        for scene in _exact_instances(shape, sizes["exact_instances"], 0.9):
            problem = Problem(scene)
            problem.risk_model  # noqa: B018
            if has_engines:
                get_planner("exact", engine="compiled", node_limit=1).solve(problem)  # kernels loaded: not timed
                t0 = time.perf_counter()
                baseline.solve(problem)
                base_times.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            plan = planner.solve(problem)
            times.append(time.perf_counter() - t0)
            engines.add(plan.stats.get("engine", "python"))
            nodes.append(int(plan.stats.get("nodes", 0)))
            proven.append(bool(plan.stats.get("proven", False)))
            c, ok = count_simple_paths_fast(problem, sizes["count_limit"])
            counts.append(c)
            complete.append(ok)
        name = f"exact-{shape[0]}x{shape[1]}"
        target = {"exact-6x6": TARGETS["exact-6x6-mean-s"], "exact-8x8": TARGETS["exact-8x8-mean-s"]}.get(name)
        mean = statistics.fmean(times)
        base_mean = statistics.fmean(base_times) if base_times else None
        out.append({"case": name, "instances": len(times), "planner": planner.name,
                    "engine": ",".join(sorted(engines)), "python_mean_s": base_mean,
                    "speedup": base_mean / mean if base_mean else None,
                    "mean_s": mean, "max_s": max(times), "times_s": times,
                    "nodes_mean": statistics.fmean(nodes), "nodes_max": max(nodes), "proven": sum(proven),
                    "bruteforce_paths_mean": statistics.fmean(counts), "bruteforce_paths_complete": all(complete),
                    "nodes_per_path": statistics.fmean(nodes) / max(1.0, statistics.fmean(counts)),
                    "target": f"mean <= {target:g} s, all proven" if target else "all proven",
                    "holds": bool(all(proven) and (target is None or mean <= target))})
    return out


def _quality_cases(sizes, log):
    out = []
    planner = _exact_planner(sizes["exact_time_limit"])
    for gamma in (0.9, 1.0):
        for shape in sizes["quality"]:
            log(f"quality {shape[0]}x{shape[1]} gamma {gamma} ...")
            ratios = {"per-vertex": [], "all-labels": []}
            proven = 0
            scenes = _exact_instances(shape, sizes["quality_instances"], gamma, seed0=100)
            for scene in scenes:
                problem = Problem(scene)
                exact = planner.solve(problem)
                proven += bool(exact.stats.get("proven", False))
                for variant, all_labels in (("per-vertex", False), ("all-labels", True)):
                    approx = get_planner("approx", all_labels=all_labels).solve(problem)
                    ratios[variant].append(approx.utility / exact.utility)
            for variant, rs in ratios.items():
                out.append({"case": f"quality-{shape[0]}x{shape[1]}-gamma{gamma:g}-{variant}", "shape": list(shape),
                            "gamma": gamma, "variant": variant, "instances": len(rs), "exact_proven": proven,
                            "mean_ratio": statistics.fmean(rs), "worst_ratio": min(rs)})
    return out


def _count_case(sizes, log):
    import networkx as nx

    shape = sizes["count_shape"]
    log(f"count {shape[0]}x{shape[1]} ...")
    scene = grid_scene(shape, 4, obstacles=0.0, seed=0, start=(0, 0))
    problem = Problem(scene)
    count_simple_paths_fast(problem, 10)  # compile or load outside the timing
    repeats = sizes["repeats"]
    ours = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        n_ours, _ = count_simple_paths_fast(problem)
        ours.append(time.perf_counter() - t0)
    g = scene.grid.to_networkx()
    start = tuple(scene.start)
    targets = set(g.nodes) - {start}
    theirs = []
    n_nx = 0
    for _ in range(max(1, repeats // 2)):
        t0 = time.perf_counter()
        n_nx = sum(1 for _ in nx.all_simple_paths(g, start, targets))
        theirs.append(time.perf_counter() - t0)
    t_ours, t_nx = statistics.median(ours), statistics.median(theirs)
    return {"case": f"count-{shape[0]}x{shape[1]}", "shape": list(shape), "start": list(start), "paths": n_ours,
            "networkx_paths": n_nx, "agree": n_ours == n_nx, "median_s": t_ours, "paths_per_s": n_ours / t_ours,
            "baseline": "networkx.all_simple_paths", "baseline_median_s": t_nx,
            "baseline_paths_per_s": n_nx / t_nx, "speedup": t_nx / t_ours}


def _compile_case(log):
    """First call on an empty numba cache, in a fresh interpreter: what a fresh machine
    pays once (the cache then persists in the package's __pycache__)."""
    log("cold compile (subprocess, empty numba cache) ...")
    code = ("import time; t=time.perf_counter(); "
            "from planner import Problem, get_planner; from bench.scenes import grid_scene; "
            "get_planner('approx').solve(Problem(grid_scene((8, 8), 8))); a=time.perf_counter()-t; "
            "get_planner('approx').solve(Problem(grid_scene((8, 8), 8, tether=5.0))); "
            "print(a, time.perf_counter()-t-a)")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        res = subprocess.run([sys.executable, "-c", code], cwd=root, env=env, capture_output=True, text=True,
                             timeout=600)
    if res.returncode != 0:
        return {"case": "cold-compile", "error": res.stderr.strip().splitlines()[-1:]}
    free_s, tether_s = (float(x) for x in res.stdout.split())
    return {"case": "cold-compile", "no_tether_first_call_s": free_s, "tether_first_call_s": tether_s}


def run(mode: str = "quick", log=lambda msg: None) -> dict:
    """Run the suite; ``mode`` is "full", "quick" or "tiny". Returns the JSON-ready
    results."""
    sizes = SIZES[mode]
    t0 = time.perf_counter()
    results = {"format": "vantage.bench/1", "mode": mode, "machine": machine_info(),
               "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    if sizes["compile_check"]:
        results["compile"] = _compile_case(log)
    results["approx"] = _approx_cases(sizes, log)
    results["exact"] = _exact_cases(sizes, log)
    results["quality"] = _quality_cases(sizes, log)
    results["count"] = _count_case(sizes, log)
    results["total_s"] = time.perf_counter() - t0
    return results


def _s(x):
    return f"{x * 1000:.1f} ms" if x < 1 else f"{x:.2f} s"


def format_table(results: dict) -> str:
    """The results as plain-text tables (Markdown-compatible)."""
    m = results["machine"]
    lines = [f"machine: {m['cores']} cores, {m['platform']}, Python {m['python']}, numpy {m['numpy']}, "
             f"scipy {m['scipy']}, numba {m['numba']}, networkx {m['networkx']}; mode {results['mode']}", ""]
    lines += ["| case | median | first call | baseline median | ratio | target | holds |",
              "|---|---|---|---|---|---|---|"]
    for r in results["approx"]:
        first = _s(r["first_call_s"]) + (" (compiled)" if r["first_call_compiled"] else "")
        lines.append(f"| {r['case']} {'x'.join(map(str, r['shape']))} {r['connectivity']}-conn | {_s(r['median_s'])} "
                     f"| {first} | {_s(r['baseline_median_s'])} | {r['ratio']:.2f}x | {r['target']} "
                     f"| {'yes' if r['holds'] else 'NO'} |")
    if "compile" in results:
        c = results["compile"]
        if "error" in c:
            lines.append(f"\ncold compile failed: {c['error']}")
        else:
            lines.append(f"\ncold first call (empty numba cache): {c['no_tether_first_call_s']:.2f} s without tether, "
                         f"+{c['tether_first_call_s']:.2f} s for the tether kernel")
    lines += ["", "| case | planner | engine | mean | max | Python engine mean | speed-up | nodes mean "
              "| bruteforce paths mean | proven | target | holds |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results["exact"]:
        paths = f"{r['bruteforce_paths_mean']:.3g}" + ("" if r["bruteforce_paths_complete"] else " (at least)")
        base = _s(r["python_mean_s"]) if r.get("python_mean_s") else "-"
        speedup = f"{r['speedup']:.1f}x" if r.get("speedup") else "-"
        lines.append(f"| {r['case']} | {r['planner']} | {r.get('engine', '')} | {_s(r['mean_s'])} | {_s(r['max_s'])} "
                     f"| {base} | {speedup} | {r['nodes_mean']:.3g} | {paths} | {r['proven']}/{r['instances']} "
                     f"| {r['target']} | {'yes' if r['holds'] else 'NO'} |")
    lines += ["", "| quality (approx / exact utility) | instances | exact proven | mean | worst |",
              "|---|---|---|---|---|"]
    for r in results["quality"]:
        lines.append(f"| {r['case']} | {r['instances']} | {r['exact_proven']} | {r['mean_ratio']:.4f} "
                     f"| {r['worst_ratio']:.4f} |")
    c = results["count"]
    lines += ["", "| count | paths | ours | paths/s | networkx.all_simple_paths | paths/s | speed-up |",
              "|---|---|---|---|---|---|---|",
              f"| {c['case']} from {c['start']} | {c['paths']} | {_s(c['median_s'])} | {c['paths_per_s']:.3g} "
              f"| {_s(c['baseline_median_s'])} | {c['baseline_paths_per_s']:.3g} | {c['speedup']:.0f}x |"]
    lines.append(f"\ntotal {results['total_s']:.1f} s")
    return "\n".join(lines)


def dump(results: dict, path: str) -> None:
    with open(path, "w") as f:
        json.dump(results, f, indent=2)
