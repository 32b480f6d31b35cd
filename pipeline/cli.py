"""The ``modalink`` click group. Subcommands live in ``pipeline/commands/<module>.py`` and are imported only
when invoked, so ``modalink --help`` stays instant (no torch / faiss / trimesh import)."""
from __future__ import annotations

import errno
import importlib
import logging
import os
import signal
import sys
import traceback

import click

from pipeline import __version__

# command name -> module in pipeline.commands exposing `command`
COMMANDS: dict[str, tuple[str, str]] = {
    "inspect": ("inspect_log", "Print a log's topics, rates, the roles modalink would use and its calibration."),
    "ingest": ("ingest", "Stream drive logs into 5 m keyframe shards (cropped RGB + completed depth)."),
    "simulate": ("simulate", "Simulate a drive through a procedural town into an MCAP or ROS 1 bag."),
    "train": ("train", "Train the ModaLink encoder on the workspace's shards."),
    "build-map": ("build_map", "Encode keyframe depth images into a new versioned descriptor map."),
    "maps": ("maps", "List and show versioned maps."),
    "localize": ("localize", "Localize a new drive's camera images against a map."),
    "evaluate": ("evaluate", "Recall@N tables and plots from a poses.parquet."),
    "export": ("export", "Export poses.parquet as TUM (evo) or MCAP (Foxglove)."),
    "demo": ("demo", "Simulate, ingest, train, map, localize and evaluate end to end."),
    "bench": ("bench", "Print performance figures (not tests)."),
    "config": ("config_cmd", "Show the effective config (a preset, a TOML file and overrides)."),
}


class LazyGroup(click.Group):
    """A group whose subcommands are imported on first use."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(COMMANDS)

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        if name not in COMMANDS:
            return None
        return importlib.import_module(f"pipeline.commands.{COMMANDS[name][0]}").command

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        # Short help from the table so --help never imports the commands.
        with formatter.section("Commands"):
            formatter.write_dl([(n, COMMANDS[n][1]) for n in self.list_commands(ctx)])


def _versions_text() -> str:
    from pipeline.versions import schema_versions

    lines = [f"modalink {__version__}"] + [f"  {name} {ver}" for name, ver in schema_versions().items()]
    return "\n".join(lines)


def _print_version(ctx: click.Context, _param: click.Parameter, value: bool) -> None:
    if not value or ctx.resilient_parsing:
        return
    click.echo(_versions_text())
    ctx.exit()


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.option("--version", is_flag=True, expose_value=False, is_eager=True, callback=_print_version,
              help="Print the modalink version and the schema versions it reads and writes.")
@click.option("--debug", is_flag=True, help="Show full tracebacks on errors.")
@click.option("-v", "--verbose", count=True, help="More log output (repeatable).")
@click.option("-q", "--quiet", is_flag=True, help="Only errors; no progress bars.")
@click.pass_context
def cli(ctx: click.Context, debug: bool, verbose: int, quiet: bool) -> None:
    """modalink: localize a camera-only car in a LiDAR map (ModaLink place recognition)."""
    from pipeline.ui import UI

    ctx.obj = UI(debug=debug, verbose=verbose, quiet=quiet)
    level = logging.ERROR if quiet else (logging.DEBUG if verbose > 1 else logging.INFO if verbose else logging.WARNING)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")


EXIT_USAGE = 64  # sysexits.h EX_USAGE: the command line itself is wrong (click's own default, 2, is InputError's)
EXIT_INTERNAL = 70  # sysexits.h EX_SOFTWARE: a bug, not the user's input
EXIT_OS = 74  # sysexits.h EX_IOERR: the machine refused a read or write (permissions, read-only, disk full)
# OS refusals that are the machine's state, not a bug: one line naming the path, not "internal error"
_OS_REFUSALS = {errno.EACCES: "check its permissions", errno.EPERM: "check its permissions",
                errno.EROFS: "the file system is read-only; write somewhere else",
                errno.ENOSPC: "the disk is full; free space or write somewhere else",
                errno.EDQUOT: "the disk quota is used up; free space or write somewhere else",
                errno.ENOTDIR: "a part of the path is a file, not a folder",
                errno.EISDIR: "it is a folder; give a file's path",
                errno.ELOOP: "a symbolic link on the path points back at itself; fix or remove it",
                errno.EFBIG: "the file is larger than this system lets a process write (ulimit -f); raise the limit "
                             "or write somewhere else"}


def _os_where(filename) -> str:
    """The path an OS refusal names; for a writer's temp file (stages/io/atomic.py) the final file's."""
    from pathlib import Path

    from stages.io.atomic import TMP_PREFIX

    if filename is None:
        return "a file"
    p = Path(str(filename))
    if p.name.startswith(TMP_PREFIX):  # .tmp-<final name>.<pid>.<random>
        return str(p.parent / p.name[len(TMP_PREFIX):].rsplit(".", 2)[0])
    return str(p)


def main(argv: list[str] | None = None) -> int:
    """Console entry point: run the CLI, map ModalinkError to one stderr line and its exit code."""
    from schemas.errors import ModalinkError

    args = list(argv if argv is not None else sys.argv[1:])
    debug = "--debug" in args
    if debug:  # accepted anywhere on the line (the error lines say "rerun with --debug"), given to the group
        args = ["--debug"] + [a for a in args if a != "--debug"]
    previous = _terminate_as_interrupt()
    try:
        cli.main(args=args, prog_name="modalink", standalone_mode=False)
    except click.exceptions.Exit as exc:
        return int(exc.exit_code or 0)
    except click.UsageError as exc:  # a mistyped command line; InputError (bad data) keeps 2
        exc.show()
        return EXIT_USAGE
    except click.ClickException as exc:
        exc.show()
        return exc.exit_code
    except click.exceptions.Abort:  # click's name for a KeyboardInterrupt (Ctrl-C, SIGTERM) inside a command
        click.echo("modalink: interrupted; rerun the same command to resume", err=True)
        return 130
    except ModalinkError as exc:
        if debug:  # the traceback, then the same line and exit status as without --debug
            traceback.print_exc()
        click.echo(f"modalink: error: {exc}", err=True)
        return exc.exit_code
    except KeyboardInterrupt:
        click.echo("modalink: interrupted; rerun the same command to resume", err=True)
        return 130
    except Exception as exc:  # noqa: BLE001 - last resort: one line unless --debug
        if debug:
            traceback.print_exc()
        if isinstance(exc, OSError) and exc.errno in _OS_REFUSALS:
            click.echo(f"modalink: error: {_os_where(exc.filename)}: {exc.strerror}; {_OS_REFUSALS[exc.errno]}", err=True)
            return EXIT_OS
        hint = "" if debug else " (rerun with --debug for a traceback)"
        click.echo(f"modalink: internal error: {type(exc).__name__}: {exc}{hint}", err=True)
        return EXIT_INTERNAL
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    return 0


def _interrupt(_signum, _frame) -> None:
    raise KeyboardInterrupt


def _default_sigterm_in_child() -> None:
    # A forked worker must die on SIGTERM as workers do (a pool's terminate), even where it is stuck in a
    # lock it inherited mid-use: a Python-level handler would only run between bytecodes, never there.
    if signal.getsignal(signal.SIGTERM) is _interrupt:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)


os.register_at_fork(after_in_child=_default_sigterm_in_child)


def _terminate_as_interrupt():
    """SIGTERM (a scheduler or `kill`) ends a command as Ctrl-C does: outputs stay whole, worker processes are
    stopped, the rerun resumes. Returns the handler it replaced (None off the main thread, where Python
    installs none)."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        return None
    return signal.signal(signal.SIGTERM, _interrupt)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
