"""Concurrent publishers and kill -9 on incremental builds, with real subprocesses on real map folders.

Three `build-map --add-drives` runs of different drives start from the same CURRENT; the test forces them
to publish at the same moment (a barrier in front of the publish lock, first attempt of each trial only),
so two must be refused with "moved ... run again" and rerun. Every trial must end with all drives in CURRENT,
one version per successful publish, and no duplicate inputs.
"""
from __future__ import annotations

import contextlib
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from stages.index.build import build_map, open_shard_set
from stages.index.loaded import open_map
from stages.index.store import current_version, list_versions, read_manifest
from tests.index.map_fixtures import tiny_model, write_drive

REPO = Path(__file__).resolve().parents[2]
TRIALS = 10

_PUBLISHER = textwrap.dedent("""
    import contextlib, io, json, sys, time
    sys.path.insert(0, {repo!r})
    from pathlib import Path
    import torch
    torch.set_num_threads(1)
    import stages.index.store as store
    from pipeline.cli import main

    ws, drive, trials, barrier = Path({ws!r}), {drive!r}, {trials}, Path({barrier!r})
    real_lock = store.publish_lock
    state = {{"calls": 0, "trial": 0}}

    @contextlib.contextmanager
    def gated(map_dir):
        state["calls"] += 1
        if state["calls"] == 2:  # the first attempt's commit: wait until all three publishers are here
            gate = barrier / str(state["trial"])
            gate.mkdir(parents=True, exist_ok=True)
            (gate / drive).touch()
            t0 = time.time()
            while len(list(gate.iterdir())) < 3 and time.time() - t0 < 60:
                time.sleep(0.01)
        with real_lock(map_dir):
            yield

    store.publish_lock = gated
    for t in range(trials):
        state["calls"], state["trial"] = 0, t
        for attempt in range(8):
            err = io.StringIO()
            with contextlib.redirect_stderr(err):
                rc = main(["build-map", "--workspace", str(ws), "--name", f"t{{t}}", "--add-drives", drive])
            print(json.dumps({{"trial": t, "attempt": attempt, "rc": rc, "err": err.getvalue().strip()}}), flush=True)
            if rc == 0 or "run again" not in err.getvalue():
                break
""")


@pytest.fixture(scope="module")
def ws(tmp_path_factory):
    root = tmp_path_factory.mktemp("conc")
    write_drive(root / "shards", "a", list(range(6)))
    for i, d in enumerate(("b", "c", "d")):
        write_drive(root / "shards", d, list(range(20 + 10 * i, 24 + 10 * i)))
    tiny_model(root / "models" / "m0" / "model.pt", seed=0)
    return root


def _base_map(root: Path, name: str, drives=("a",), batch_size: int = 16, kind: str = "flat") -> Path:
    from stages.encoder.api import load_encoder

    enc = load_encoder(root / "models" / "m0" / "model.pt")
    sets = [open_shard_set(d, root / "shards" / d) for d in drives]
    build_map(sets, enc, root / "maps" / name, map_name=name, model_name="m0", batch_size=batch_size, index_kind=kind)
    return root / "maps" / name


@pytest.mark.slow
def test_three_concurrent_add_drives_never_lose_a_drive(ws, tmp_path):
    base = _base_map(ws, "base")
    for t in range(TRIALS):
        shutil.copytree(base, ws / "maps" / f"t{t}")
    procs = [subprocess.Popen([sys.executable, "-c", _PUBLISHER.format(repo=str(REPO), ws=str(ws), drive=d, trials=TRIALS,
                                                                       barrier=str(tmp_path / "barrier"))],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
             for d in ("b", "c", "d")]
    logs = []
    for p in procs:
        out, err = p.communicate(timeout=600)
        assert p.returncode == 0, err[-2000:]
        logs += [json.loads(ln) for ln in out.splitlines() if ln.startswith("{")]
    refusals = [r for r in logs if r["rc"] != 0]
    assert all(r["err"].startswith("modalink: error: map t") and r["err"].endswith("while this build ran; run again")
               for r in refusals), refusals[:3]
    for t in range(TRIALS):
        first = [r for r in logs if r["trial"] == t and r["attempt"] == 0]
        assert sorted(r["rc"] for r in first) == [0, 6, 6]  # one wins the forced race, two are refused
        assert all(any(r["trial"] == t and r["rc"] == 0 and r is not s for r in logs) for s in first)
        maps = ws / "maps" / f"t{t}"
        cur = current_version(maps)
        m = open_map(maps / cur).manifest  # verified against its sha256s
        assert sorted(m.drives) == ["a", "b", "c", "d"] and m.keyframe_count == 2 * 18  # x the default two views
        versions = list_versions(maps)
        assert len(versions) == 4 and cur == versions[-1]  # v1 + one version per successful publish
        fps = [read_manifest(maps / v).fingerprint for v in versions]
        assert len(set(fps)) == 4  # never two versions of the same inputs
        chain = [read_manifest(maps / v).parent_version for v in versions]
        assert chain == [None, "v0001", "v0002", "v0003"]
        assert not [p for p in maps.iterdir() if p.name.startswith(".tmp-")]


_SERVER = textwrap.dedent("""
    import os, sys, time
    sys.path.insert(0, {repo!r})
    from pathlib import Path
    import torch
    torch.set_num_threads(1)  # the same threads in every fork: the same descriptor bits
    import stages.encoder.api, stages.index.build  # imported once; each build runs in a fork of this process
    root = Path({root!r})
    print("READY", flush=True)
    for line in sys.stdin:
        map_dir = Path(line.strip())
        pid = os.fork()
        if pid == 0:
            from stages.encoder.api import load_encoder
            from stages.index.build import build_map, open_shard_set
            enc = load_encoder(root / "models" / "m0" / "model.pt")
            sets = [open_shard_set(d, root / "shards" / d) for d in ("a", "b", "c", "d")]
            t0 = time.perf_counter()
            build_map(sets, enc, map_dir, map_name="k", model_name="m0", batch_size=4, index_kind={kind!r})
            print("T", time.perf_counter() - t0, flush=True)
            os._exit(0)
        print("PID", pid, flush=True)
        _, status = os.waitpid(pid, 0)
        print("EXIT", os.waitstatus_to_exitcode(status), flush=True)
""")


class _Builder:
    """A process with modalink imported that forks one build per request (no import cost per build)."""

    def __init__(self, root: Path, kind: str):
        code = _SERVER.format(repo=str(REPO), root=str(root), kind=kind)
        self.p = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=REPO)
        assert self._line("READY") == "READY"

    def _line(self, prefix: str) -> str:
        while True:
            line = self.p.stdout.readline()
            assert line, "builder process ended"
            if line.startswith(prefix):
                return line.strip()

    def start(self, map_dir: Path) -> int:
        self.p.stdin.write(f"{map_dir}\n")
        self.p.stdin.flush()
        return int(self._line("PID").split()[1])

    def wait(self) -> int:
        return int(self._line("EXIT").split()[1])

    def close(self) -> None:
        self.p.stdin.close()
        self.p.wait(timeout=60)


def _files(version_dir: Path) -> dict[str, bytes]:
    """Every file of a version but its manifest (which carries the time it was made): rows, index, codes."""
    files = {p.name: p.read_bytes() for p in version_dir.iterdir() if p.name != "manifest.json"}
    assert set(files) == {"index.faiss", *(f"{kind}-{d}.parquet" for kind in ("rows", "codes") for d in "abcd")}
    return files


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["compact"])
def test_kill_9_at_random_points_of_an_incremental_build(ws, kind):
    base = _base_map(ws, f"kbase-{kind}", drives=("a", "b"), batch_size=4, kind=kind)
    ref_dir = ws / "maps" / f"kref-{kind}"
    shutil.copytree(base, ref_dir)
    builder = _Builder(ws, kind)
    try:
        builder.start(ref_dir)  # the uninterrupted run, and its duration
        duration_s = float(builder._line("T").split()[1])
        assert builder.wait() == 0
        ref = _files(ref_dir / current_version(ref_dir))
        assert read_manifest(ref_dir / current_version(ref_dir)).reused_drives == ["a", "b"]
        rng = random.Random(16)
        seen = []
        for t in range(TRIALS):
            maps = ws / "maps" / f"k{kind}{t}"
            shutil.copytree(base, maps)
            pid = builder.start(maps)
            time.sleep(rng.uniform(0.0, 1.2 * duration_s))
            with contextlib.suppress(ProcessLookupError):  # it may have finished already
                os.kill(pid, signal.SIGKILL)
            killed = builder.wait() == -signal.SIGKILL
            cur = current_version(maps)
            seen.append(cur if killed else "done")
            lm = open_map(maps / cur)  # CURRENT is complete and verified against its manifest's sha256s
            assert lm.index.ntotal == lm.manifest.keyframe_count in (10, 18)
            del lm
            builder.start(maps)  # the rerun, in a fresh fork like the uninterrupted run
            assert builder.wait() == 0
            assert current_version(maps) == "v0002" and list_versions(maps) == ["v0001", "v0002"]
            assert _files(maps / "v0002") == ref  # byte-identical to the uninterrupted run
            assert not [q for q in maps.iterdir() if q.name.startswith(".tmp-")]
    finally:
        builder.close()
    print("kill outcomes", seen, "build s", duration_s)
    assert "v0001" in seen, seen  # some kills landed before the publish
