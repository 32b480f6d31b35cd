"""The CLI shell: --version, error mapping to one stderr line + exit code, --debug tracebacks."""
from __future__ import annotations

import subprocess
import sys


from pipeline.cli import COMMANDS


def test_version_lists_schema_versions(run_cli):
    code, out, _ = run_cli("--version")
    assert code == 0
    assert out.splitlines()[0] == "modalink 0.1.0"
    from schemas.shard import SHARD_CONTRACT

    assert f"modalink.shard {SHARD_CONTRACT}" in out


def test_help_lists_every_command_without_importing_them():
    # --help must stay instant: no torch/faiss/trimesh import.
    code = (
        "import sys; from pipeline.cli import main; rc = main(['--help']);"
        "heavy = [m for m in ('torch', 'faiss', 'trimesh', 'pyarrow', 'cv2') if m in sys.modules];"
        "print('HEAVY', heavy); sys.exit(rc)"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert "HEAVY []" in res.stdout
    for name in COMMANDS:
        assert name in res.stdout


def test_modalink_error_is_one_line_with_its_exit_code(run_cli, tmp_path):
    bad = tmp_path / "c.toml"
    bad.write_text("[train\n")
    code, out, err = run_cli("config", "--config", bad)
    assert code == 5
    assert err.count("\n") == 1 and err.startswith(f"modalink: error: {bad}: invalid TOML")
    assert "Traceback" not in err


def test_debug_shows_the_traceback(tmp_path):
    bad = tmp_path / "c.toml"
    bad.write_text("[train\n")
    res = subprocess.run([sys.executable, "-m", "pipeline.cli", "--debug", "config", "--config", str(bad)],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 5  # the error's own exit status, as without --debug
    assert "Traceback" in res.stderr and "ConfigError" in res.stderr
    assert res.stderr.rstrip().splitlines()[-1].startswith(f"modalink: error: {bad}: invalid TOML")
    missing = tmp_path / "none.parquet"
    res = subprocess.run([sys.executable, "-m", "pipeline.cli", "--debug", "evaluate", str(missing)],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "Traceback" in res.stderr and "none.parquet: not found" in res.stderr


def test_usage_error_exit_64_apart_from_input_errors(run_cli, tmp_path):
    code, _, err = run_cli("config", "--preset", "huge")
    assert code == 64
    assert "Invalid value for '--preset'" in err
    code, _, err = run_cli("ingest", "--no-such-flag")
    assert code == 64 and "No such option '--no-such-flag'" in err
    # a bad input file (InputError) exits 2: a script tells the two apart
    code, _, err = run_cli("evaluate", str(tmp_path / "missing.parquet"))
    assert code == 2 and "missing.parquet: not found" in err
