"""Our own tests use the fixtures we publish for users' scripted tests (docs/mission.md),
and keep the two tiers honest.

``pytest -m "not slow"`` is the unit tier: no process started, no network, no flight, no
compiled kernel run (the line of sight's, a fraction of a second to compile, excepted): a
plan that names no engine runs the Python engine (``VANTAGE_ENGINE=python``), whatever this
machine's kernel cache holds. In that run a test that starts a
process or runs compiled kernels (itself or through a fixture it is the first to use) fails,
naming what it did, so that it gets marked ``slow`` or plans with the Python engine (the
README's command runs both tiers). Every run ends with its wall time."""

from __future__ import annotations

import subprocess
import time

import pytest

pytest_plugins = ["mission.pytest_plugin"]

_STARTED = time.monotonic()
#: Kernels a unit test may compile: small enough for the tier's budget.
_UNIT_KERNELS = {"planner.los_kernel"}
_UNIT_FAMILIES = {"line_of_sight"}
_current = {"item": None, "done": []}


def _unit_run(config) -> bool:
    return (config.getoption("markexpr") or "").replace(" ", "") == "notslow"


def _guarded() -> str | None:
    item = _current["item"]
    if item is None or item.get_closest_marker("slow") is not None:
        return None
    return item.nodeid


def pytest_configure(config):
    if not _unit_run(config):
        if not hasattr(config, "workerinput") and config.getoption("collectonly") is False:
            _build_kernels_ahead(config)
        return
    popen = subprocess.Popen.__init__

    def no_process(self, *args, **kwargs):
        name = _guarded()
        if name is not None:
            _current["done"].append(f"{name} starts a process: mark it slow (the unit tier starts none)")
            raise AssertionError(_current["done"][-1])
        popen(self, *args, **kwargs)

    subprocess.Popen.__init__ = no_process
    from numba.core import event

    class Compiles(event.Listener):
        def on_start(self, ev):
            module = ev.data["dispatcher"].py_func.__module__
            name = _guarded()
            if name is not None and module.startswith("planner.") and module not in _UNIT_KERNELS:
                _current["done"].append(f"{name} compiles kernels of {module}: mark it slow or plan with the "
                                        "Python engine (the unit tier compiles none)")

        def on_end(self, ev):
            pass

    event.register("numba:compile", Compiles())
    from planner import warmup

    ensure = warmup.ensure

    def unit_ensure(family):  # a compiled planner asked for its kernels: cached or not, it needs them
        name = _guarded()
        if name is not None and family not in _UNIT_FAMILIES:
            _current["done"].append(f"{name} runs the {family} kernels: mark it slow or plan with the Python "
                                    "engine (the unit tier needs no kernel family)")
        return ensure(family)

    warmup.ensure = unit_ensure
    # and a plan that names no engine runs the Python engine (the same plans, bit for bit),
    # whatever this machine's kernel cache holds: the tier is the same on every machine
    import os

    from planner.base import ENGINE_ENV

    os.environ[ENGINE_ENV] = "python"


def _build_kernels_ahead(config) -> None:
    """The whole run (both tiers): the kernel families are built once, by a process of
    their own started now, beside the first tests, in the order the tests need them (the
    service's families first); a test that needs one waits for its lock and loads it
    (:mod:`planner.warmup`). Nothing when the cache holds them already."""
    import sys

    from planner import warmup

    if all(warmup.cached(f) for f in warmup.FAMILIES):
        return
    proc = subprocess.Popen([sys.executable, "-c", "from planner.warmup import build_all; build_all()"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    config.add_cleanup(lambda: _stop(proc))


def _stop(proc) -> None:
    if proc.poll() is None:
        proc.kill()
    proc.wait()


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item):
    _current["item"] = item  # before any fixture: a module fixture's work counts for its first user


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_teardown(item):
    yield
    done, _current["done"], _current["item"] = _current["done"], [], None
    if done:
        raise AssertionError("; ".join(sorted(set(done))))


def pytest_terminal_summary(terminalreporter):
    terminalreporter.write_line(f"suite wall time: {time.monotonic() - _STARTED:.0f} s (this pytest process, "
                                "from its start)")
