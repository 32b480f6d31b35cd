"""The ``--executor / --ray-address / --workers`` options shared by ingest, build-map and localize."""
from __future__ import annotations

import click

from pipeline.executors.base import EXECUTORS


def executor_options(f):
    """Add ``executor``, ``ray_address`` and ``workers`` parameters to a click command."""
    f = click.option("--workers", type=int, default=None,
                     help="Local worker processes, or CPUs of a local Ray cluster (default: all cores).")(f)
    f = click.option("--ray-address", default=None, metavar="ADDR",
                     help="Join an existing Ray cluster ('auto', 'ray://head:10001'); default: start a local one.")(f)
    f = click.option("--executor", type=click.Choice(EXECUTORS), default="local", show_default=True,
                     help="Run on this machine's process pool or on Ray.")(f)
    return f
