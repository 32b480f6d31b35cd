"""The ingest bench drops the page cache only when asked (--drop-caches) and starts no shell."""
from __future__ import annotations

import subprocess

import stages.bench.ingest as bench
from stages.bench.ingest import measure_log, write_bench_mcap


def test_page_cache_is_dropped_only_with_the_flag_and_no_shell_runs(tmp_path, monkeypatch):
    log = tmp_path / "z.mcap"
    write_bench_mcap(log, 0.01, n_points=5_000, compression="zstd")
    calls: list = []
    real_run = subprocess.run

    def checked_run(args, *a, **kw):
        assert isinstance(args, list) and all(isinstance(x, str) for x in args), args
        assert not kw.get("shell"), "the bench must not run shell strings"
        calls.append(args[0])
        return real_run(args, *a, **kw)

    monkeypatch.setattr(bench.subprocess, "run", checked_run)
    drops: list[int] = []

    def no_drop() -> bool:
        raise AssertionError("the page cache was dropped without --drop-caches")

    monkeypatch.setattr(bench, "_drop_caches", no_drop)
    fig = measure_log(log, tmp_path, repeats=1)
    assert fig["keyframes"] == 2 and calls.count("cat") == 1
    monkeypatch.setattr(bench, "_drop_caches", lambda: drops.append(1) or True)
    measure_log(log, tmp_path, repeats=2, drop_caches=True)
    assert len(drops) == 4  # before each cat and each ingest


def test_cli_documents_the_flag(run_cli):
    code, out, _ = run_cli("bench", "ingest", "--help")
    assert code == 0 and "--drop-caches" in out and "machine-wide" in out
