"""How many torch threads a training run takes on a machine other work may share."""
from __future__ import annotations

import os
import time


def busy_cores(sample_s: float = 0.3) -> float:
    """Cores busy right now, from two /proc/stat samples ``sample_s`` apart (Linux); else the 1-min load.

    Why not the load average alone: it lags by a minute, so a stage that starts right after another
    (the demo: ingest, then train) would see the finished stage's load and take one thread of two.
    """
    def snap():
        with open("/proc/stat") as fh:
            vals = [float(v) for v in fh.readline().split()[1:]]
        idle = vals[3] + (vals[4] if len(vals) > 4 else 0.0)  # idle + iowait
        return sum(vals), idle

    try:
        t0, i0 = snap()
        time.sleep(sample_s)
        t1, i1 = snap()
        return (os.cpu_count() or 1) * (1.0 - (i1 - i0) / max(t1 - t0, 1e-9))
    except (OSError, ValueError, IndexError):
        try:
            return float(os.getloadavg()[0])
        except OSError:  # pragma: no cover - no load average on this platform
            return 0.0


def auto_threads(requested: int) -> int:
    """torch threads for training: ``requested`` if > 0, else the cores not busy with other work now.

    Why: on a small shared machine, two OpenMP threads on a CPU that other processes also load spin at
    every barrier; measured on 2 busy cores, 1 thread encoded 571 images/s and 2 threads 39. On an idle
    machine all cores are used.
    """
    if requested > 0:
        return requested
    cores = os.cpu_count() or 1
    busy = int(busy_cores() + 0.5)
    return max(1, min(cores, cores - busy))
