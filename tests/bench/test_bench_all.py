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
    missing = run_entry(Entry("x", "stages.bench.no_such_area", ("bench_x",)), quick=True)
    assert missing == {"status": "not available", "reason": "stages.bench.no_such_area: No module named 'stages.bench.no_such_area'"}
    nofn = run_entry(Entry("x", "stages.bench.completion", ("bench_nothing",)), quick=True)
    assert nofn == {"status": "not available", "reason": "stages.bench.completion has none of bench_nothing"}
    failed = run_entry(Entry("x", "stages.bench.completion", ("time_completion",), quick={"width": -5}), quick=True)
    assert failed["status"] == "failed" and failed["error"].startswith("ValueError")
