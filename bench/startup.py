"""Start-up: what a person waits for at the shell, whole processes, medians.

    python -m bench.startup [--repeat 5] [--cold 2] [--baseline-tree PATH]

Times ``vantage --help``, ``vantage scenes``, a warm ``vantage plan demo-2d`` (its
kernels in the cache) and ``python -c "import numba"`` (the floor any numba program
pays), interleaved so that all see the same machine load; then the cold first plan
(``vantage plan demo-2d`` with an empty cache folder: the kernels compiled), ``--cold``
times, reporting wall and CPU (user + system) seconds: on a shared machine the CPU time
is the steadier of the two.

``--baseline-tree PATH`` runs the same commands from another checkout (e.g. a
``git worktree`` of an older commit) in the same run, for before/after ratios.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _run(argv, env) -> tuple[float, float]:
    """(wall, cpu) seconds of one child process that must succeed."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    r = subprocess.run(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=env["_CWD"])
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(argv)} failed: {r.stderr.strip()[-500:]}")
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def _env(tree: Path, cache: str) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "VANTAGE_CACHE_DIR")}
    env.update(PYTHONPATH=str(tree), NUMBA_CACHE_DIR=cache, _CWD=str(tree))
    return env


def measure(tree: Path, repeat: int, cold: int) -> dict:
    py = sys.executable
    out = {}
    with tempfile.TemporaryDirectory(prefix="vantage-bench-cache-") as warm_cache:
        env = _env(tree, warm_cache)
        # fill the cache: `vantage warmup` where it exists (a first small plan alone would run the
        # Python engine and compile nothing), else the first plan
        filled = subprocess.run([py, "-m", "vantage", "warmup"], env=env, capture_output=True, cwd=env["_CWD"])
        if filled.returncode != 0:
            _run([py, "-m", "vantage", "plan", "demo-2d"], env)
        cases = {"--help": [py, "-m", "vantage", "--help"], "scenes": [py, "-m", "vantage", "scenes"],
                 "plan demo-2d (warm)": [py, "-m", "vantage", "plan", "demo-2d"],
                 "plan demo-2d (warm, compiled engine)": [py, "-m", "vantage", "plan", "demo-2d", "--engine",
                                                          "compiled"],
                 "import numba": [py, "-c", "import numba"]}
        # a tree from before `--engine` cannot run that case: it is left out of its column
        optional = {"plan demo-2d (warm, compiled engine)"}
        times = {k: [] for k in cases}
        for _ in range(repeat):
            for name, argv in list(cases.items()):
                try:
                    times[name].append(_run(argv, env)[0])
                except SystemExit:
                    if name not in optional:
                        raise
                    del cases[name], times[name]
        out.update({k: statistics.median(v) for k, v in times.items()})
    colds = []
    for _ in range(cold):
        with tempfile.TemporaryDirectory(prefix="vantage-bench-cold-") as empty:
            colds.append(_run([py, "-m", "vantage", "plan", "demo-2d"], _env(tree, empty)))
    if colds:
        out["plan demo-2d (cold) wall"] = statistics.median(w for w, _ in colds)
        out["plan demo-2d (cold) cpu"] = statistics.median(c for _, c in colds)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--cold", type=int, default=2, help="cold first plans (each compiles, 10-20 s)")
    ap.add_argument("--baseline-tree", type=Path, help="another checkout to measure in the same run")
    args = ap.parse_args(argv)
    trees = {"this tree": ROOT}
    if args.baseline_tree:
        trees = {"baseline": args.baseline_tree.resolve(), **trees}
    results = {name: measure(tree, args.repeat, args.cold) for name, tree in trees.items()}
    names = list(dict.fromkeys(case for r in results.values() for case in r))
    print(f"{'case (median s)':38s}" + "".join(f"{t:>12s}" for t in results)
          + ("   ratio" if len(results) == 2 else ""))
    for case in names:
        row = [results[t].get(case) for t in results]
        ratio = f"   {row[1] / row[0]:5.2f}" if len(row) == 2 and None not in row and row[0] > 0 else ""
        print(f"{case:38s}" + "".join(f"{v:12.2f}" if v is not None else f"{'-':>12s}" for v in row) + ratio)
    for t, r in results.items():
        print(f"{t}: warm plan / import numba = {r['plan demo-2d (warm)'] / r['import numba']:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
