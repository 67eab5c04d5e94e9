"""The `collage` console command: one click group; subcommands live in `collage.commands`.

Each module in `COMMAND_MODULES` exposes `commands: list[click.Command]`. Heavy imports
(torch, mujoco) stay inside the command functions so `collage --help` is instant.
"""

from __future__ import annotations

import contextlib
import importlib
import logging
import os
import signal
import sys
from collections.abc import Iterator

import click

from collage import __version__
from collage.errors import ResumableError, UserError

COMMAND_MODULES = (
    "data",
    "generate",
    "embed",
    "retrieve",
    "policy",
    "checkpoint",
    "experiment",
    "cache",
    "serve",
    "export",
)


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="collage")
@click.option("-v", "--verbose", count=True, help="More log output (-v info, -vv debug).")
def cli(verbose: int) -> None:
    """Retrieval-augmented few-shot imitation learning (COLLAGE)."""
    level = logging.WARNING - 10 * min(verbose, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")


for _name in COMMAND_MODULES:
    for _command in importlib.import_module(f"collage.commands.{_name}").commands:
        cli.add_command(_command)


@contextlib.contextmanager
def _terminate_like_ctrl_c(main_pid: int) -> Iterator[None]:
    """SIGTERM (kill, a scheduler's stop) unwinds like Ctrl-C, so temporary outputs are
    removed by their `finally` blocks instead of being left behind; worker processes
    forked from this one keep the default (immediate) termination."""

    def handler(signum: int, frame: object) -> None:
        if os.getpid() != main_pid:
            signal.signal(signum, signal.SIG_DFL)
            os.kill(os.getpid(), signum)
            return
        raise KeyboardInterrupt

    try:
        previous = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread: leave the default
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def main(argv: list[str] | None = None) -> int:
    """Entry point: user errors, usage errors and a full disk become one line on stderr
    and exit code 2."""
    from collage.atomic import disk_full_error, is_disk_full

    def one_line(text: str) -> str:
        # One line, even when the message quotes a library's multi-line error.
        return " ".join(line.strip() for line in str(text).splitlines() if line.strip())

    try:
        with _terminate_like_ctrl_c(os.getpid()):
            code = cli.main(args=argv, prog_name="collage", standalone_mode=False)
    except UserError as err:
        click.echo(f"collage: error: {one_line(str(err))}", err=True)
        return 2
    except ResumableError as err:
        click.echo(f"collage: error: {one_line(str(err))}", err=True)
        return 1
    except click.exceptions.Abort:
        click.echo("collage: aborted", err=True)
        return 130
    except click.UsageError as err:
        path = err.ctx.command_path if err.ctx is not None else "collage"
        message = one_line(err.format_message()).rstrip(".")
        click.echo(f"{path}: error: {message} (see `{path} --help`)", err=True)
        return err.exit_code
    except click.ClickException as err:
        click.echo(f"collage: error: {one_line(err.format_message())}", err=True)
        return err.exit_code
    except KeyboardInterrupt:
        click.echo("collage: interrupted", err=True)
        return 130
    except (OSError, RuntimeError) as err:
        # A writer that did not name its file: still one line, never a traceback.
        if not is_disk_full(err):
            raise
        where = getattr(err, "filename", None) or "output"
        click.echo(f"collage: error: {one_line(str(disk_full_error(where, err)))}", err=True)
        return 2
    return code if isinstance(code, int) else 0  # a command's ctx.exit(n)


if __name__ == "__main__":
    sys.exit(main())
