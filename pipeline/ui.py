"""Terminal output: progress bars (tqdm), info/warning lines, tables. Stages never print; they report
progress through the callbacks this module hands them."""
from __future__ import annotations

import sys
from contextlib import contextmanager
from typing import Callable, Iterator

import click


class UI:
    """What the CLI knows about the terminal: verbosity, debug, progress bars."""

    def __init__(self, debug: bool = False, verbose: int = 0, quiet: bool = False):
        self.debug = debug
        self.verbose = verbose
        self.quiet = quiet

    def info(self, message: str) -> None:
        """A line on stdout unless --quiet."""
        if not self.quiet:
            click.echo(message)

    def detail(self, message: str) -> None:
        """A line on stderr with -v only."""
        if self.verbose and not self.quiet:
            click.echo(message, err=True)

    def warn(self, message: str) -> None:
        """A warning line on stderr (shown even with --quiet? no: quiet means errors only)."""
        if not self.quiet:
            click.echo(f"modalink: warning: {message}", err=True)

    @contextmanager
    def progress(self, total: int | None, desc: str, unit: str = "it") -> Iterator[Callable[..., None]]:
        """Yield ``update(n=1, total=None, **postfix)``; draws a tqdm bar on stderr when it is a terminal."""
        from tqdm import tqdm

        disable = self.quiet or not sys.stderr.isatty()
        bar = tqdm(total=total, desc=desc, unit=unit, disable=disable, leave=False, dynamic_ncols=True)

        def update(n: int = 1, total: int | None = None, **postfix: object) -> None:
            if total is not None:
                bar.total = total
                bar.refresh()
            if n:
                bar.update(n)
            if postfix:
                bar.set_postfix({k: (f"{v:.3g}" if isinstance(v, float) else v) for k, v in postfix.items()}, refresh=False)

        try:
            yield update
        finally:
            bar.close()

    def table(self, headers: list[str], rows: list[list[object]]) -> None:
        """A plain aligned table on stdout."""
        if self.quiet:
            return
        cells = [[str(h) for h in headers]] + [[_fmt(c) for c in r] for r in rows]
        widths = [max(len(r[i]) for r in cells) for i in range(len(headers))]
        for j, r in enumerate(cells):
            click.echo("  ".join(c.rjust(w) if j and _numeric(c) else c.ljust(w) for c, w in zip(r, widths)).rstrip())
            if j == 0:
                click.echo("  ".join("-" * w for w in widths))


def _fmt(c: object) -> str:
    if isinstance(c, float):
        return f"{c:.3f}"
    return str(c)


def _numeric(s: str) -> bool:
    try:
        float(s.rstrip("%"))
        return True
    except ValueError:
        return False
