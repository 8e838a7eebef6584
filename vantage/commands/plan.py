"""``vantage plan``, ``vantage scenes`` and ``vantage count-paths``."""

from __future__ import annotations

import json
import signal
import sys
import threading

# Only light modules at the top (a fast --help): the planners, numpy and scipy are loaded
# by the command that runs.
from mission.scenes import bundled_scenes
from planner.errors import PlanningError
from planner.names import BUILTIN

__all__ = ["register"]


def register(sub) -> None:
    p = sub.add_parser("plan", help="plan the maximum-utility path of a scene",
                       description="Plan the path whose discounted viewpoint reward per unit of "
                       "explicit risk is highest, from the scene's start, and explain its risk.")
    p.add_argument("scene", metavar="SCENE", help="scene file, or a bundled scene name (see `vantage scenes`)")
    p.add_argument("--algorithm", "-a", default="approx", choices=sorted(BUILTIN),
                   help="planner (default: approx)")
    p.add_argument("--all-labels", action="store_true",
                   help="approx: score every directional label, not only each vertex's minimum-risk one")
    p.add_argument("--time-limit", type=float, metavar="S",
                   help="exact: stop after S seconds and return the incumbent with its optimality gap")
    p.add_argument("--node-limit", type=int, metavar="N",
                   help="exact: stop after N nodes and return the incumbent with its optimality gap")
    p.add_argument("--engine", choices=("auto", "compiled", "python"), default=None,
                   help="approx and exact: the compiled kernels, the Python engine (the same plan, bit for bit), or "
                   "auto (default: Python for a small search while the compiled kernel is not built or loaded)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the map")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="override a field of the scene's risk or reward settings (docs/risk-model.md), e.g. "
                   "--set risk.combination=fuzzy (repeatable; checked as the scene file's own fields)")
    # mission.export's FORMATS, written out: importing it (numpy, scipy) would slow --help
    p.add_argument("--export", action="append", default=[], metavar="FILE", type=_export_file,
                   help="also write the plan to FILE, in the format its extension names: .plan (QGroundControl "
                   "plan), .waypoints (MAVLink waypoint file, QGC WPL 110) or .svg (a picture: map, plan, greedy "
                   "path, tether, risk along the path); repeatable. .plan and .waypoints need the scene's "
                   "geo-reference (docs/export.md)")
    p.set_defaults(func=_plan)

    s = sub.add_parser("scenes", help="list the bundled scenes")
    s.set_defaults(func=_scenes)

    w = sub.add_parser("warmup", help="compile the planner's kernels now (for install scripts and ExecStartPre)",
                       description="Compile (or load from the cache) every compiled kernel the planners use, "
                       "so that the first plan of a service or a shell is fast. Prints where the cache is "
                       "and how long it took.")
    w.set_defaults(func=_warmup)

    c = sub.add_parser("count-paths", help="count the simple paths from a scene's start",
                       description="Count the simple paths with at least one edge from the start "
                       "(the number the paper's exact algorithm enumerates). The last line is the count.")
    c.add_argument("scene", metavar="SCENE")
    c.add_argument("--json", action="store_true")
    c.set_defaults(func=_count)


def _export_file(text: str) -> str:
    """argparse type of ``--export``: a file name with a known extension."""
    import argparse

    from mission.export import export_format
    from planner.errors import ExportError

    try:
        export_format(text)
    except ExportError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    return text


def _plan_options(args, stop) -> dict:
    options = {}
    if args.all_labels:
        options["all_labels"] = True
    if args.algorithm in ("approx", "exact"):
        options["engine"] = args.engine or "auto"  # a small first plan does not wait for the compiler
    elif args.engine is not None:
        raise PlanningError(f"--engine applies to --algorithm approx or exact only, not {args.algorithm}")
    limits = {"time_limit": args.time_limit, "node_limit": args.node_limit}
    if args.algorithm == "exact":
        options.update({k: v for k, v in limits.items() if v is not None})
        options["stop"] = stop
        if sys.stderr.isatty():
            options["progress"] = _show_progress
    elif any(v is not None for v in limits.values()):
        raise PlanningError("--time-limit and --node-limit apply to --algorithm exact only")
    return options


def _show_progress(p: dict) -> None:
    print(f"\r  nodes {p['nodes']:>10,}  pruned {p['pruned']:>10,}  incumbent {p['utility']:.4f}  "
          f"bound {p['upper_bound']:.4f}  gap {100 * p['gap']:5.1f}%  {p['elapsed']:6.1f} s",
          end="", file=sys.stderr, flush=True)


def _announce_compile(command: str, modules=("fast_kernels",)) -> float | None:
    """Say on stderr that the kernels of ``modules`` are about to be compiled (a cold
    cache); the start time, or None when they are cached."""
    import time

    from planner import cachedir  # no numba needed to know

    if all(cachedir.kernels_cached(m) for m in modules):
        return None
    took = "about a minute" if "bnb_kernels" in modules else "about 10-20 s"  # exact's kernels: ~45 s of CPU more
    print(f"vantage {command}: compiling the planner's kernels for this machine, once ({took}); "
          f"cache: {cachedir.cache_state()}. `vantage warmup` does this ahead of time.", file=sys.stderr, flush=True)
    return time.monotonic()


def _plan(args) -> int:
    import time

    from mission.render import format_plan, render_map
    from mission.scenes import load_scene
    from planner import Problem, get_planner, greedy_plan

    scene = load_scene(args.scene)
    if args.set:
        scene = _with_settings(scene, args.set)
    if args.export:  # only then: the writers are not free to import
        from mission.export import FORMATS, check_exports, export_format, write_exports

        formats = check_exports(args.export, scene)  # a missing geo-reference fails before the search
    stop = threading.Event()
    planner = get_planner(args.algorithm, **_plan_options(args, stop))
    problem = Problem(scene)
    python_first = args.algorithm in ("approx", "exact") and planner.python_first(problem)
    kernels = ("fast_kernels", "bnb_kernels") if args.algorithm == "exact" else ("fast_kernels",)
    cold = (_announce_compile("plan", kernels) if args.algorithm in ("approx", "exact") and not python_first
            else None)
    # Ctrl-C stops an exact search cleanly: it returns the incumbent with its gap.
    previous = signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        plan = planner.solve(problem)
    finally:
        signal.signal(signal.SIGINT, previous)
        if "progress" in planner.config and planner.config["progress"] is not None:
            print(file=sys.stderr)
    if cold is not None:
        print(f"vantage plan: compiled and planned in {time.monotonic() - cold:.1f} s", file=sys.stderr)
    if plan.stats.get("engine") == "python" and str(plan.stats.get("engine_reason")).startswith(
            "compiled kernel not built yet"):
        print("vantage plan: planned with the Python engine (the same plan, bit for bit): the compiled kernels "
              "are not built yet on this machine; `vantage warmup` builds them, once (about 10-20 s for approx, "
              "about a minute with exact's)", file=sys.stderr)
    if args.json:
        out = plan.to_dict()
        out["scene"] = scene.name
        print(json.dumps(out))
    else:
        print(render_map(scene, plan))
        print(format_plan(scene, plan))
        if plan.tether is not None:
            print(tether_line(plan.tether))
    if args.export:
        greedy = greedy_plan(problem) if ".svg" in formats else None
        for path in write_exports(args.export, scene, plan, greedy=greedy, risk_model=problem.risk_model):
            # after --json, stdout holds only the JSON object
            print(f"wrote {path} ({FORMATS[export_format(path)]})", file=sys.stderr if args.json else sys.stdout)
    return 0


def tether_line(tether: dict) -> str:
    """The plan's tether in one line (:attr:`planner.Plan.tether`): the longest the bound
    gets along the path against the limit, and the longest estimate; in 2-D both are the
    taut string's exact length. Where the bound is the route, the bound at the cell where
    coming home along the path costs most, plus that way home (and the reserve owed at
    the start, when there is one), which together are what the limit holds."""
    bound, estimate = max(tether["length_bound"]), max(tether["length_estimate"])
    limit = f"limit {tether['max_length']:g} m"
    if tether.get("bound") == "exact":
        return f"tether     {bound:.3f} m ({limit}), exact"
    if tether.get("bound") == "extruded":
        return f"tether     bound {bound:.3f} m ({limit}, exact: extruded world), estimate {estimate:.3f} m"
    home = tether["home_bound"]
    k = home.index(max(home))
    way = f"way home {tether['way_home'][k]:.3f} m"
    if tether.get("reserve"):
        way += f" ({tether['reserve']:.3f} m owed at the start)"
    return (f"tether     bound {tether['length_bound'][k]:.3f} m + {way} = {home[k]:.3f} m ({limit}, laid + route), "
            f"estimate {estimate:.3f} m")


def _with_settings(scene, settings: list[str]):
    """The scene with ``--set risk.FIELD=VALUE`` / ``reward.FIELD=VALUE`` applied: written
    back to its file form, changed there, and read again, so every value gets the checks
    (and the error naming the field) that the same value in a scene file gets. A VALUE is
    read as JSON (numbers, lists), else as a string."""
    from planner.errors import SceneError
    from planner.scene import scene_from_dict, scene_to_dict

    data = scene_to_dict(scene)
    for item in settings:
        key, eq, text = item.partition("=")
        section, dot, name = key.partition(".")
        if not eq or not dot or not name or section not in ("risk", "reward"):
            raise SceneError("--set", f"expected risk.FIELD=VALUE or reward.FIELD=VALUE, got {item!r}")
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            value = text
        data.setdefault(section, {})[name] = value
    return scene_from_dict(data, name=scene.name)


def warm_up() -> dict:
    """Compile (or load) every kernel: the free and the tethered directional search, the
    expanded lower stage and the POI line of sight, on a small scene, and the exact
    planner's compiled branch and bound (one set of kernels for every scene). Returns
    seconds per part and the cache's location."""
    import time

    from planner import Problem, cachedir, get_planner, scene_from_dict

    base = {"format": "vantage.scene/1", "resolution": 0.5, "occupancy": ["......", "..#...", "......", "......"],
            "start": [0, 0], "connectivity": 8, "poi": {"position": [2.5, 1.5]}}
    from planner.reward import load_line_of_sight

    out = {}
    for name, extra in (("free", {}), ("tethered", {"tether": {"anchor": [0, 0], "max_length": 10.0}})):
        t0 = time.monotonic()
        get_planner("approx", engine="compiled").solve(Problem(scene_from_dict({**base, **extra})))
        out[name] = time.monotonic() - t0
    t0 = time.monotonic()
    load_line_of_sight()
    out["line_of_sight"] = time.monotonic() - t0
    t0 = time.monotonic()
    tethered = Problem(scene_from_dict({**base, "tether": {"anchor": [0, 0], "max_length": 10.0}}))
    get_planner("exact", engine="compiled", node_limit=20).solve(tethered)
    out["exact"] = time.monotonic() - t0
    out["cache"] = cachedir.cache_state()
    return out


def _warmup(args) -> int:
    cold = _announce_compile("warmup", ("fast_kernels", "bnb_kernels"))
    times = warm_up()
    print(f"kernels ready: {times['free']:.1f} s (free), {times['tethered']:.1f} s (tethered), "
          f"{times['exact']:.1f} s (exact); "
          f"{'compiled' if cold is not None else 'loaded from the cache'}; cache: {times['cache']}")
    return 0


def _scenes(args) -> int:
    scenes = bundled_scenes()
    width = max(map(len, scenes), default=0)
    for name, description in scenes.items():
        print(f"{name:<{width}}  {description}")
    return 0


def _count(args) -> int:
    from mission.scenes import load_scene
    from planner import Problem
    from planner.bruteforce import count_simple_paths

    scene = load_scene(args.scene)
    n = count_simple_paths(Problem(scene))
    if args.json:
        print(json.dumps({"scene": scene.name, "simple_paths": n}))
    else:
        print(n)
    return 0
