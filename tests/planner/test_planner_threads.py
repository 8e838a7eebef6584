"""A planning job in a thread lets the process's other threads run: the compiled searches
release the GIL (``nogil``). Held, a search of a few seconds froze everything else in the
process for as long: with ``planner.worker = "thread"`` (and in every MissionStack, where the
simulated vehicle is a thread of the same process) the vehicle's telemetry stopped and the
link watchdog declared the link lost in the middle of a flight."""

from __future__ import annotations

import threading
import time

import pytest

from planner import plan_scene
from tests.helpers import random_scene


@pytest.mark.slow
def test_the_searches_are_compiled_to_release_the_gil():
    """The kernels a search runs in, every one of them marked ``nogil`` (the rule, read
    from numba's own options: no stopwatch)."""
    from planner import bnb_kernels, fast_kernels, los_kernel

    for kernel in (fast_kernels._search_free, fast_kernels._search_tethered,
                   bnb_kernels.start, bnb_kernels.resume, bnb_kernels.turn_walk_table, los_kernel.los_kernel):
        assert kernel.targetoptions.get("nogil"), kernel.py_func.__qualname__


@pytest.mark.slow
def test_a_search_in_a_thread_does_not_stop_the_other_threads(monkeypatch):
    """The other threads run while it does: a ticker thread counts its ticks while the
    compiled search itself runs (the kernel call alone, timed from inside the worker).
    Held, the GIL lets none through (the search is one call of compiled code: the ticker
    waits to get the GIL back from its sleep); released, the ticker runs on (hundreds of
    ticks on an idle machine, fewer on a loaded one, never none)."""
    from planner import fast_kernels

    scene = random_scene(3, shape=(150, 150), connectivity=8, tether=1e3)
    plan_scene(random_scene(3, shape=(6, 6), connectivity=8, tether=1e3), "approx", engine="compiled")  # loaded
    kernel = fast_kernels._search_tethered
    span = {}

    def timed(*args):
        span["start"] = time.perf_counter()
        try:
            return kernel(*args)
        finally:
            span["end"] = time.perf_counter()

    monkeypatch.setattr(fast_kernels, "_search_tethered", timed)
    worker = threading.Thread(target=plan_scene, args=(scene, "approx"), kwargs={"engine": "compiled"})
    ticks = []
    worker.start()
    while worker.is_alive():
        ticks.append(time.perf_counter())
        time.sleep(0.001)
    worker.join()
    inside = [t for t in ticks if span["start"] < t < span["end"]]
    assert len(inside) >= 3, (len(inside), span["end"] - span["start"])
