"""The compiled kernels, compiled once per cache folder, whatever the number of processes.

numba compiles a kernel at its first call in a process and saves the machine code in the
cache folder (:mod:`planner.cachedir`); a second process finds it there and loads it. Two
processes that start cold at once (a service and its improvement worker, ``vantage
warmup`` in a unit's ExecStartPre while the unit's service starts, the workers of a test
run) would each compile the same kernels, minutes of CPU for nothing. So the kernels are
compiled in families, each on a tiny problem of its own, under a lock per family in the
cache folder (``compile-<family>.lock``, an ``flock``): the first process compiles, the
others wait and then load what it saved.

* :data:`FAMILIES` - the families, in the order ``vantage warmup`` builds them.
* :func:`ensure` - the family ready in this process (compiled or loaded), at most one
  compiler per cache folder; the planners call it before their first kernel call.
* :func:`cached` - whether the cache folder holds a family already (no numba needed).

A family's tiny problem has the argument types of every real one (the kernels take flat
arrays: one set of kernels serves every grid size and dimension), so once it is compiled
a real plan only loads.
"""

from __future__ import annotations

import contextlib
import os
import threading
import time

from .cachedir import CACHE_DIR, kernels_cached

__all__ = ["FAMILIES", "ensure", "cached", "compile_lock", "build_all"]

#: family -> (module, a function whose cached code says the family is built), in build order.
FAMILIES = {
    "free": ("fast_kernels", "_search_free"),
    "tethered": ("fast_kernels", "_search_tethered"),
    "line_of_sight": ("los_kernel", "los_kernel"),
    "exact": ("bnb_kernels", "resume"),
}

_READY: set[str] = set()  # the families this process has compiled or loaded
_BUILDING = threading.local()  # a family being built in this thread (its own calls pass)
_PROCESS_LOCK = threading.RLock()  # one builder per process too (flock is per open file)


def cached(family: str) -> bool:
    """Whether the cache folder holds ``family``'s kernels (a warm start)."""
    module, function = FAMILIES[family]
    return kernels_cached(module, function)


@contextlib.contextmanager
def compile_lock(family: str):
    """Hold this cache folder's compile lock of ``family`` (one lock a family: two
    processes may build two families at once; nothing without a writable cache folder:
    then every process compiles its own, and nothing is shared to wait for)."""
    with _PROCESS_LOCK:
        if CACHE_DIR is None:
            yield
            return
        import fcntl

        CACHE_DIR.mkdir(parents=True, exist_ok=True)
        fd = os.open(CACHE_DIR / f"compile-{family}.lock", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(fd, fcntl.LOCK_UN)
        finally:
            os.close(fd)


def ensure(family: str) -> float | None:
    """Make ``family``'s kernels ready in this process: loaded from the cache folder, or
    compiled there on the family's tiny problem, by one process at a time (the others
    wait for the compile lock and then load). Returns the seconds it compiled for, or
    None when nothing was compiled here (loaded, or ready already)."""
    if family in _READY or getattr(_BUILDING, "family", None) is not None:
        return None
    if cached(family):
        _READY.add(family)  # the first real call loads it
        return None
    with compile_lock(family):
        if cached(family):  # built by another process while this one waited
            _READY.add(family)
            return None
        t0 = time.monotonic()
        _BUILDING.family = family
        try:
            _build(family)
        finally:
            _BUILDING.family = None
        _READY.add(family)
        return time.monotonic() - t0


def build_all(order=("tethered", "free", "line_of_sight", "exact")) -> dict:
    """Every family ready, in ``order`` (the service's first, the exact planner's last):
    ``{family: seconds compiling, or None when loaded}``. For a process started to build
    them ahead of the ones that will need them (``vantage warmup``, a test run)."""
    return {family: ensure(family) for family in order}


def _scenes(tethered: bool):
    """The family's tiny problems: a 2-D grid and, tethered, the two kinds of 3-D world
    (a floating box, whose tether bound is the route's; a pillar, extruded, whose bound
    is the 2-D string's), so that every kernel a real plan calls is built here."""
    from .base import Problem
    from .scene import scene_from_dict

    base = {"format": "vantage.scene/1", "resolution": 0.5, "occupancy": ["......", "..#...", "......", "......"],
            "start": [0, 0], "connectivity": 8, "poi": {"position": [2.5, 1.5]}}
    if not tethered:
        return [Problem(scene_from_dict(base))]
    tether = {"tether": {"anchor": [0, 0], "max_length": 10.0}}
    box = [[[0] * 3 for _ in range(3)] for _ in range(3)]
    box[1][1][1] = 1
    pillar = [[[0] * 2 for _ in range(3)] for _ in range(3)]
    pillar[1][1] = [1, 1]
    worlds = [{**base, **tether}]
    for occupancy in (box, pillar):
        worlds.append({"format": "vantage.scene/1", "resolution": 0.5, "occupancy": occupancy, "start": [0, 0, 0],
                       "connectivity": 26, "rewards": [[[0.1] * len(occupancy[0][0])] * 3] * 3,
                       "tether": {"anchor": [0, 0, 0], "max_length": 10.0}})
    return [Problem(scene_from_dict(w)) for w in worlds]


def _build(family: str) -> None:
    """Call ``family``'s kernels once, on its tiny problems (numba compiles and saves them)."""
    from .base import get_planner

    if family == "line_of_sight":
        from .reward import load_line_of_sight

        load_line_of_sight()
    elif family == "exact":
        from .bnb import build_compiled_tables

        for problem in _scenes(tethered=True):
            get_planner("exact", engine="compiled", node_limit=20).solve(problem)
        build_compiled_tables(_scenes(tethered=True)[0])
    else:
        for problem in _scenes(tethered=family == "tethered"):
            get_planner("approx", engine="compiled").solve(problem)
