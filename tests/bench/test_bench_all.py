"""`modalink bench all`: one JSON report; missing or failing stages are recorded, not crashes."""
from __future__ import annotations

import json

from pipeline.bench_suite import Entry, run_entry


def test_bench_all_writes_one_report(tmp_path, run_cli):
    report = tmp_path / "r.json"
    code, out, err = run_cli("bench", "all", "--quick", "--only", "completion_per_crop", "--work-dir", tmp_path / "w",
                             "--json", report)
    assert code == 0, err
    assert "== completion_per_crop: ok" in out and f"wrote {report}" in out
    r = json.loads(report.read_text())
    assert r["schema"] == "modalink.bench-report" and r["size"] == "quick"
    assert list(r["figures"]) == ["completion_per_crop"]
    fig = r["figures"]["completion_per_crop"]
    assert fig["status"] == "ok" and fig["function"] == "stages.bench.completion.time_completion"
    assert r["machine"]["cpus"] >= 1 and "modalink.shard" in r["versions"]


def test_missing_and_failing_stages_are_recorded():
    missing = run_entry(Entry("x", "stages.bench.no_such_area", "bench_x"), quick=True)
    assert missing == {"status": "not available", "reason": "stages.bench.no_such_area: No module named 'stages.bench.no_such_area'"}
    nofn = run_entry(Entry("x", "stages.bench.completion", "bench_nothing"), quick=True)
    assert nofn == {"status": "not available", "reason": "stages.bench.completion has no function bench_nothing"}
    failed = run_entry(Entry("x", "stages.bench.completion", "time_completion", quick={"width": -5}), quick=True)
    assert failed["status"] == "failed" and failed["error"].startswith("ConfigError: fov.out_width -5")


def test_an_option_the_function_does_not_take_fails_the_entry():
    res = run_entry(Entry("x", "stages.bench.completion", "time_completion", quick={"repeats": 1, "workspace": "ws"}),
                    quick=True)
    assert res == {"status": "failed", "error": "stages.bench.completion.time_completion takes no option(s) workspace "
                                                "(it takes: width, height, repeats, density, seed); fix the entry 'x' in "
                                                "pipeline/bench_suite.py"}


def test_every_entry_of_the_table_names_a_function_and_options_it_takes(tmp_path):
    import importlib

    from pipeline.bench_suite import entries, unknown_options

    table = entries(tmp_path, tmp_path / "ws")
    assert [e.key for e in table] == ["ingest_vs_cat", "completion_per_crop", "simulate_fps", "encode", "search",
                                      "localize", "ray_scaling", "incremental_map", "large_map"]
    for e in table:
        fn = getattr(importlib.import_module(e.module), e.function)
        assert unknown_options(fn, e.quick) == [] and unknown_options(fn, e.full) == [], e.key
