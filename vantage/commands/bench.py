"""``vantage bench``: the planner benchmark suite (bench/), printed as a table and
optionally saved as JSON."""

from __future__ import annotations

import sys

__all__ = ["register"]


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "bench", help="benchmark the planners against their baselines",
        description="Run the benchmark suite of the planners: approx against scipy's Dijkstra on the expanded "
                    "(vertex, direction) graph, exact against bruteforce's path count, approx/exact solution "
                    "quality, and simple-path counting against networkx. Medians of several runs; ratios to "
                    "baselines measured in the same run.")
    size = p.add_mutually_exclusive_group()
    size.add_argument("--quick", action="store_true", help="a small run (well under a minute)")
    size.add_argument("--tiny", action="store_true", help="toy sizes that only exercise the suite (for tests)")
    p.add_argument("--json", metavar="FILE", help="also write the results as JSON to FILE")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.add_argument("--exact", action="store_true",
                   help="also the exact planner on issue 14's cases (python -m bench.exact_bounds: 8x8 gamma 1, "
                        "12x12 8-conn with and without a tether, demo-2d, 32x32), both engines, with and without "
                        "aspiration, in the same run (several minutes; with --quick or --tiny: 3 seeds, 1 s limits)")
    p.set_defaults(func=run)


def run(args) -> int:
    from bench.suite import dump, format_table
    from bench.suite import run as run_suite

    from .common import UsageError, check_output_path

    if args.json:
        check_output_path(args.json, "--json")  # before the run, not after minutes of it
    mode = "tiny" if args.tiny else "quick" if args.quick else "full"

    def log(msg):
        if not args.quiet:
            print(msg, file=sys.stderr, flush=True)

    results = run_suite(mode, log)
    print(format_table(results))
    if args.exact:
        from bench import exact_bounds

        short = mode != "full"
        rows = exact_bounds.run(exact_bounds.CASES, 1.0 if short else None, 1, range(3 if short else 10),
                                aspiration=("on", "off"), log=log)
        results["exact_bounds"] = rows
        print()
        print(exact_bounds.summary(rows))
    if args.json:
        try:
            dump(results, args.json)
        except OSError as e:
            raise UsageError(f"--json {args.json}: cannot write: {e.strerror}") from None
    return 0
