"""A planning job in a thread lets the process's other threads run: the compiled searches
release the GIL (``nogil``). Held, a search of a few seconds froze everything else in the
process for as long: with ``planner.worker = "thread"`` (and in every MissionStack, where the
simulated vehicle is a thread of the same process) the vehicle's telemetry stopped and the
link watchdog declared the link lost in the middle of a flight."""

from __future__ import annotations

import threading
import time

from planner import plan_scene
from tests.helpers import random_scene


def test_a_search_in_a_thread_does_not_stop_the_other_threads():
    scene = random_scene(3, shape=(150, 150), connectivity=8, tether=1e3)
    plan_scene(random_scene(3, shape=(6, 6), connectivity=8, tether=1e3), "approx")  # compiled before timing
    span = {}

    def job():
        span["start"] = time.perf_counter()
        plan_scene(scene, "approx")
        span["end"] = time.perf_counter()

    worker = threading.Thread(target=job)
    ticks = []
    worker.start()
    while worker.is_alive():
        ticks.append(time.perf_counter())
        time.sleep(0.001)
    worker.join()
    ticks = [t for t in ticks if span["start"] <= t <= span["end"]] + [span["end"]]
    ticks.insert(0, span["start"])
    longest = max(b - a for a, b in zip(ticks, ticks[1:]))
    # held, the longest gap is the search itself (about 0.9 of the job); released, it is
    # this thread's own sleep and scheduling (about 0.005 of the job, idle machine)
    assert longest < 0.25 * (span["end"] - span["start"]), (longest, span["end"] - span["start"], len(ticks))
