"""`-q/--quiet`, one flag with one meaning on every command that draws progress bars."""

from __future__ import annotations

import functools
import inspect
from collections.abc import Callable
from typing import Any

import click

from collage.progress import silenced

QUIET_HELP = "No progress bars."


def quiet_option(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Add `-q/--quiet` to a click command. A command with a `quiet` parameter gets the
    flag's value (to pass as `progress=not quiet`); every bar its run draws, in this
    process or one it starts, stays silent either way (`collage.progress.silenced`)."""
    takes = "quiet" in inspect.signature(fn).parameters

    @functools.wraps(fn)
    def wrapper(*args: Any, quiet: bool, **kwargs: Any) -> Any:
        with silenced(quiet):
            return fn(*args, **({"quiet": quiet} if takes else {}), **kwargs)

    return click.option("-q", "--quiet", "quiet", is_flag=True, help=QUIET_HELP)(wrapper)
