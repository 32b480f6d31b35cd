"""Executors on real worker processes and a real local Ray cluster (2 CPUs): order, retries, failures."""
from __future__ import annotations

import pytest

import task_fns
from pipeline.executors import TaskResult, get_executor
from schemas.errors import ConfigError


@pytest.fixture(params=["local", "ray"])
def ex(request):
    if request.param == "ray":
        return request.getfixturevalue("ray_ex")
    return get_executor("local", workers=2)


def test_results_in_item_order_with_values(ex):
    res = ex.map_tasks(task_fns.square, [(f"n{i}", i) for i in range(5)])
    assert [r.name for r in res] == ["n0", "n1", "n2", "n3", "n4"]
    assert [r.value for r in res] == [0, 1, 4, 9, 16]
    assert all(r.ok and r.attempts == 1 for r in res)


def test_failed_item_reported_by_name_others_finish(ex):
    seen: list[str] = []
    res = ex.map_tasks(task_fns.fail_on_negative, [("a", 1), ("bad", -3), ("c", 5)], retries=1,
                       on_result=lambda r: seen.append(r.name))
    assert res[0] == TaskResult("a", True, 2, attempts=1)
    assert res[2] == TaskResult("c", True, 6, attempts=1)
    assert res[1].ok is False and res[1].attempts == 1  # an InputError: no retry
    assert res[1].error == "item -3 is negative"
    assert sorted(seen) == ["a", "bad", "c"]


def test_transient_failure_succeeds_on_retry(ex, tmp_path):
    res = ex.map_tasks(task_fns.fail_first_attempt, [("t", str(tmp_path))], retries=1)
    assert res == [TaskResult("t", True, "ok", attempts=2)]
    (tmp_path / "attempted").unlink()
    res = ex.map_tasks(task_fns.fail_first_attempt, [("t", str(tmp_path))], retries=0)
    assert res == [TaskResult("t", False, error="OSError: transient: disk hiccup", attempts=1)]


def test_local_inline_with_one_worker():
    ex = get_executor("local", workers=1)
    assert ex.runs_inline(3) and not get_executor("local", workers=2).runs_inline(3)
    assert [r.value for r in ex.map_tasks(lambda x: x + 1, [("a", 1), ("b", 2)])] == [2, 3]


def test_ray_cluster_has_two_cpus(ray_ex):
    assert ray_ex.workers == 2 and ray_ex.gpus == 0


def test_bad_executor_options():
    with pytest.raises(ConfigError, match="unknown executor 'spark'; choose one of: local, ray"):
        get_executor("spark")
    with pytest.raises(ConfigError, match="--ray-address needs --executor ray"):
        get_executor("local", ray_address="auto")
    with pytest.raises(ConfigError, match="--workers must be >= 1, got 0"):
        get_executor("local", workers=0)
    with pytest.raises(ConfigError, match="executor items must have unique names; repeated: a"):
        get_executor("local").map_tasks(task_fns.square, [("a", 1), ("a", 2)])


@pytest.mark.parametrize("kind", ["InputError", "CalibrationError", "ConfigError", "SchemaVersionError"])
def test_deterministic_errors_run_once(ex, tmp_path, kind):
    res = ex.map_tasks(task_fns.count_and_fail, [("x", (str(tmp_path), kind))], retries=1)
    assert res[0].ok is False and res[0].attempts == 1 and res[0].error == f"{kind} failure"
    assert len(list(tmp_path.iterdir())) == 1  # the task body ran exactly once


def test_transient_error_runs_twice(ex, tmp_path):
    res = ex.map_tasks(task_fns.count_and_fail, [("x", (str(tmp_path), "os"))], retries=1)
    assert res[0].ok is False and res[0].attempts == 2 and res[0].error == "OSError: os failure"
    assert len(list(tmp_path.iterdir())) == 2


def test_lost_ray_worker_is_retried(ray_ex, tmp_path):
    res = ray_ex.map_tasks(task_fns.die_first_attempt, [("w", str(tmp_path))], retries=1)
    assert res == [TaskResult("w", True, "ok", attempts=2)]


def test_inline_run_does_not_retry_input_errors(tmp_path):
    ex = get_executor("local", workers=1)
    res = ex.map_tasks(task_fns.count_and_fail, [("x", (str(tmp_path), "InputError"))], retries=1)
    assert res[0].attempts == 1 and len(list(tmp_path.iterdir())) == 1


def _sleep_and_say(path: str) -> str:
    import os
    import time

    with open(path, "w") as f:
        f.write(str(os.getpid()))
    time.sleep(120)
    return path


def test_an_interrupted_pool_leaves_no_worker_running(tmp_path):
    import multiprocessing
    import os
    import time
    from concurrent.futures import ProcessPoolExecutor

    from pipeline.executors.local import stop_workers

    pool = ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn"))
    marks = [tmp_path / f"w{i}" for i in range(2)]
    futures = [pool.submit(_sleep_and_say, str(m)) for m in marks] + [pool.submit(_sleep_and_say, str(tmp_path / "q"))]
    deadline = time.monotonic() + 60
    while not all(m.exists() and m.read_text() for m in marks) and time.monotonic() < deadline:
        time.sleep(0.1)
    pids = [int(m.read_text()) for m in marks]
    t0 = time.monotonic()
    stop_workers(pool)  # what Ctrl-C or SIGTERM does to a running map_tasks
    assert time.monotonic() - t0 < 10  # not the 120 s the tasks would take
    for pid in pids:
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
    assert not (tmp_path / "q").exists() and futures[2].done()  # the queued task never ran


def test_sigterm_ends_a_command_as_ctrl_c_does(tmp_path):
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    out = tmp_path / "long.mcap"
    repo = Path(__file__).resolve().parents[2]
    proc = subprocess.Popen([sys.executable, "-c", "import sys; from pipeline.cli import main; sys.exit(main())",
                             "simulate", "--seconds", "600", "--rate", "2", "--width", "32", "--height", "16",
                             "--azimuth-res", "2", "--no-shadows", "--out", str(out)],
                            cwd=repo, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(6)  # past the town build, into the frames
    proc.send_signal(signal.SIGTERM)
    _stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130 and stderr.strip().splitlines()[-1] == (
        "modalink: interrupted; rerun the same command to resume"), stderr
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp-")]
