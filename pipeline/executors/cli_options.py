"""The ``--executor / --ray-address / --workers`` options shared by ingest, build-map and localize."""
from __future__ import annotations

import click

from pipeline.executors.base import EXECUTORS


def executor_options(f):
    """Add ``executor``, ``ray_address`` and ``workers`` parameters to a click command."""
    f = click.option("--workers", type=int, default=None,
                     help="Worker processes (local), CPUs of a started Ray cluster, and encoder actors for build-map/localize "
                          "(default: all cores; one in-process encoder for local build-map/localize).")(f)
    f = click.option("--ray-address", default=None, metavar="ADDR",
                     help="Join an existing Ray cluster ('auto', 'ray://head:10001'); default: start a local one.")(f)
    f = click.option("--executor", type=click.Choice(EXECUTORS), default="local", show_default=True,
                     help="Run on this machine's process pool or on Ray.")(f)
    return f
