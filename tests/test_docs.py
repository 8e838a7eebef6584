"""The docs and the README stay true to the code."""

from __future__ import annotations

import dataclasses
import json
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from planner.config import RewardConfig, RiskConfig

ROOT = Path(__file__).resolve().parents[1]


def test_every_tunable_is_documented():
    text = (ROOT / "docs" / "risk-model.md").read_text()
    for cls in (RiskConfig, RewardConfig):
        for f in dataclasses.fields(cls):
            assert f"`{f.name}`" in text, f"{cls.__name__}.{f.name} is not in docs/risk-model.md"


@pytest.mark.slow
def test_readme_quick_start_runs_the_demo_mission():
    readme = (ROOT / "README.md").read_text()
    block = readme.split("## Quick start", 1)[1].split("```sh", 1)[1].split("```", 1)[0]
    first, second = [line for line in block.strip().splitlines() if line.strip()][:2]
    # The first command ends in the main job; run that part with this interpreter.
    main_job = shlex.split(first.split("&&")[-1])
    assert main_job[0] == "vantage"
    proc = subprocess.run([sys.executable, "-m", "vantage", *main_job[1:]], capture_output=True, text=True,
                          timeout=300, cwd=ROOT)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "collisions: none" in proc.stdout and "utility" in proc.stdout
    # The second command is what CI runs.
    ci = (ROOT / ".ci" / "run").read_text()
    assert second.strip() in ci


@pytest.mark.slow
def test_readme_plan_example_is_what_plan_prints():
    proc = subprocess.run([sys.executable, "-m", "vantage", "plan", "demo-2d"], capture_output=True, text=True,
                          timeout=300, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    readme = (ROOT / "README.md").read_text()
    example = readme.split("## Reading `vantage plan`", 1)[1].split("```", 2)[1]
    for line in example.splitlines():
        if line.startswith(("utility", "reward", "risk", "  state", "  turns")):
            assert line.strip() in proc.stdout, line
    assert "|   SooooooooG   |" in proc.stdout


@pytest.mark.slow
def test_plan_json_has_the_promised_fields():
    proc = subprocess.run([sys.executable, "-m", "vantage", "plan", "demo-2d", "--json"], capture_output=True,
                          text=True, timeout=300, cwd=ROOT)
    out = json.loads(proc.stdout)
    for key in ("path", "reward", "risk", "utility", "risk_breakdown", "algorithm", "stats"):
        assert key in out
    assert out["path"][0] == [3, 2]


@pytest.mark.slow
def test_count_paths_last_line_is_a_bare_integer(tmp_path):
    scene = {"format": "vantage.scene/1", "resolution": 1.0, "occupancy": ["...", "..."], "start": [0, 0],
             "connectivity": 4}
    path = tmp_path / "s.json"
    path.write_text(json.dumps(scene))
    proc = subprocess.run([sys.executable, "-m", "vantage", "count-paths", str(path)], capture_output=True,
                          text=True, timeout=60, cwd=ROOT)
    assert proc.returncode == 0
    import networkx as nx

    g = nx.grid_2d_graph(2, 3)
    expected = sum(len(list(nx.all_simple_paths(g, (0, 0), t))) for t in g if t != (0, 0))
    assert proc.stdout.strip().splitlines()[-1] == str(expected)
