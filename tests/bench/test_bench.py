"""``vantage bench`` runs and writes the documented JSON structure (toy sizes: this
checks the suite, not the timings)."""

from __future__ import annotations

import json

import pytest

from vantage import cli


def _parse(argv):
    return cli.build_parser().parse_args(argv)


@pytest.mark.slow
def test_bench_tiny_writes_json(tmp_path, capsys):
    out = tmp_path / "bench.json"
    args = _parse(["bench", "--tiny", "--quiet", "--json", str(out)])
    assert args.func(args) == 0
    table = capsys.readouterr().out
    assert "approx-2d" in table and "networkx" in table
    data = json.loads(out.read_text())
    assert data["format"] == "vantage.bench/1" and data["mode"] == "tiny"
    assert {"cores", "python", "numpy", "scipy", "numba"} <= set(data["machine"])
    assert [r["case"] for r in data["approx"]] == ["approx-2d", "approx-2d-tether", "approx-3d"]
    for r in data["approx"]:
        assert {"median_s", "first_call_s", "baseline_median_s", "ratio", "target", "holds", "labels"} <= set(r)
        assert r["ratio"] == r["median_s"] / r["baseline_median_s"]
        assert r["engine"] == "compiled"
    for r in data["exact"]:
        assert {"mean_s", "max_s", "nodes_mean", "bruteforce_paths_mean", "proven", "instances", "holds"} <= set(r)
        # the compiled engine, its Python baseline measured in the same run
        assert r["engine"] == "compiled" and r["python_mean_s"] > 0 and r["speedup"] > 0
    variants = {(r["gamma"], r["variant"]) for r in data["quality"]}
    assert variants == {(g, v) for g in (0.9, 1.0) for v in ("per-vertex", "all-labels")}
    for r in data["quality"]:
        assert 0 < r["worst_ratio"] <= r["mean_ratio"] <= 1 + 1e-9
    count = data["count"]
    assert count["agree"] and count["paths"] == count["networkx_paths"] > 0


@pytest.mark.slow
def test_exact_bounds_rows_compare_aspiration_in_the_same_run():
    from bench import exact_bounds

    rows = exact_bounds.run(["12x12-8c"], 5.0, 1, range(2), engines=("compiled",), aspiration=("on", "off"),
                            log=lambda msg: None)
    assert [(r["instance"], r["aspiration"]) for r in rows] == [(0, "on"), (0, "off"), (1, "on"), (1, "off")]
    for on, off in zip(rows[::2], rows[1::2]):  # the same optimum either way, when both prove it
        if on["proven"] and off["proven"]:
            assert on["utility"] == pytest.approx(off["utility"], rel=1e-12)
    table = exact_bounds.summary(rows)
    assert "| 12x12-8c | compiled | paired | on |" in table and "| 12x12-8c | compiled | paired | off |" in table


@pytest.mark.slow
def test_the_3d_tether_plans_compare_counts_the_plans_that_could_not_come_home():
    """bench.tether_plans measure-3d / compare-3d, the source of docs/risk-model.md's table of
    the way home: one run against itself changes nothing; a plan whose way home is over its
    tether is counted."""
    from bench.tether_plans import compare_3d, measure_3d

    runs = measure_3d(sets=(("random", (3.0,)), ("demo-3d", (3.0,))), seeds=2)
    assert [r["set"] for r in runs] == ["random", "random", "demo-3d"]
    assert all(r["home"] <= r["tether"] + 1e-9 for r in runs)
    same = compare_3d(runs, runs)
    assert "random tether 3 m: plans 2, changed 0, old plans that could not come home by the bound 0" in same
    old = [dict(r, home=r["tether"] + 1.0, path=[]) if r["set"] == "demo-3d" else r for r in runs]
    assert "demo-3d tether 3 m: plans 1, changed 1, old plans that could not come home by the bound 1 (new 0)" in (
        compare_3d(old, runs))
