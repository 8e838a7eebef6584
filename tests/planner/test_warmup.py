"""Kernels compiled once per cache folder (:mod:`planner.warmup`): processes that start
cold at once do not each compile the same kernels; the first compiles, the others wait
for the compile lock and load what it saved."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

_PROBE = """
import json, sys, time
from planner.warmup import ensure
t0 = time.monotonic()
compiled = ensure(sys.argv[1])
print(json.dumps({"compiled": compiled, "done": time.monotonic()}))
"""


@pytest.mark.slow
def test_two_cold_processes_compile_a_family_once(tmp_path):
    """The smallest family (the line of sight), in an empty cache folder, asked for by two
    processes at the same moment: exactly one compiles it."""
    env = {**os.environ, "VANTAGE_CACHE_DIR": str(tmp_path)}
    env.pop("NUMBA_CACHE_DIR", None)
    procs = [subprocess.Popen([sys.executable, "-c", _PROBE, "line_of_sight"], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT) for _ in range(2)]
    results = []
    for p in procs:
        out, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
        results.append(json.loads(out.strip().splitlines()[-1]))
    compiled = [r for r in results if r["compiled"] is not None]
    loaded = [r for r in results if r["compiled"] is None]
    assert len(compiled) == 1 and len(loaded) == 1, results
    # the one that loaded was done only once the compiler had saved the kernels
    assert loaded[0]["done"] >= compiled[0]["done"] - 0.5
    assert list(tmp_path.rglob("los_kernel.los_kernel-*.nbi"))


@pytest.mark.slow
def test_every_kernel_a_plan_calls_is_in_a_family():
    """With the families built, real plans (2-D and 3-D, tethered and not, approx and
    exact) compile nothing: every kernel they call came from a family, and with one
    signature (a second would be a second copy of its machine code). Decisive on a cold
    cache (a fresh clone's CI run builds the families here); on a warm one a kernel left
    out of every family may have been cached by an earlier run."""
    from numba.core import event

    from mission.scenes import load_scene
    from planner import bnb_kernels, fast_kernels, los_kernel, plan_scene
    from planner.warmup import FAMILIES, ensure

    for family in FAMILIES:
        ensure(family)
    compiled = []

    class Listener(event.Listener):
        def on_start(self, ev):
            compiled.append(ev.data["dispatcher"].py_func.__qualname__)

        def on_end(self, ev):
            pass

    with event.install_listener("numba:compile", Listener()):
        for name in ("demo-2d", "demo-3d", "paper-corridors"):
            plan_scene(load_scene(name), "approx", engine="compiled")
            plan_scene(load_scene(name), "exact", engine="compiled", node_limit=50)
    assert compiled == []
    twice = [f"{m.__name__}.{n}" for m in (bnb_kernels, fast_kernels, los_kernel) for n in dir(m)
             if hasattr(getattr(m, n), "signatures") and len(getattr(m, n).signatures) > 1]
    assert twice == []
