"""Command-line flags generated from settings dataclasses (collage.commands.settings_options).

A field added to a dataclass is a flag, with its type, default and description as help,
without an edit in the command; `collage retrieve` and `collage segment` take every
field of RetrievalOptions / SegmentParams this way.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Annotated, Any, Literal

import click
import pytest
from click.testing import CliRunner
from pydantic import Field

from collage.commands.retrieve import retrieve_command, segment_command
from collage.commands.settings_options import field_infos, flag_name, settings_options
from collage.errors import UserError
from collage.retrieval.kinds import RetrievalOptions
from collage.retrieval.segment import SegmentParams
from collage.settings import settings, validate


@settings
@dataclass(frozen=True)
class WithMinGap(RetrievalOptions):
    """RetrievalOptions with one more field, as a contributor would add it."""

    min_gap: Annotated[int, Field(ge=0, description="Frames kept between two matches.")] = 3
    exact: Annotated[bool, Field(description="Exact search.")] = True
    mode: Annotated[Literal["fast", "slow"], Field(description="How.")] = "fast"


def _command(cls: type, **kw: Any) -> click.Command:
    @click.command()
    @settings_options(cls, "options", **kw)
    def cmd(options: dict[str, Any]) -> None:
        click.echo(repr(validate(cls, options, "test: option")))

    return cmd


def test_a_new_field_is_a_flag_with_its_help_type_and_default() -> None:
    cmd = _command(WithMinGap)
    run = CliRunner().invoke(cmd, ["--help"], terminal_width=200)
    assert run.exit_code == 0
    assert "--min-gap INTEGER" in run.output
    assert "Frames kept between two matches. [>= 0]" in run.output
    assert "[default: 3]" in run.output
    assert "--exact / --no-exact" in run.output and "--mode [fast|slow]" in run.output
    assert "--k INTEGER" in run.output  # the inherited fields too
    run = CliRunner().invoke(cmd, ["--min-gap", "7", "--no-exact", "--mode", "slow", "--k", "5"])
    assert run.exit_code == 0, run.output
    assert (
        "min_gap=7, exact=False, mode='slow'" in run.output
        and "k=5," in run.output
        and "prune_dims=None" in run.output
    )


def test_bounds_are_checked_by_the_config_checker() -> None:
    run = CliRunner().invoke(_command(WithMinGap), ["--min-gap", "-1"])
    assert isinstance(run.exception, UserError)
    assert str(run.exception) == "test: option.min_gap: must be >= 0, got -1"


def test_exclude_help_extra_and_unsupported_types() -> None:
    cmd = _command(RetrievalOptions, exclude=("per_segment",), help_extra={"k": "More."})
    names = {p.name for p in cmd.params}
    assert not any("per_segment" in n for n in names) and len(names) == 6
    k = next(p for p in cmd.params if "--k" in p.opts)
    assert isinstance(k, click.Option) and k.help is not None and "More." in k.help
    with pytest.raises(KeyError, match="no flag"):
        settings_options(RetrievalOptions, "o", help_extra={"nope": "x"})

    @dataclass(frozen=True)
    class Odd:
        table: dict[str, int] = dataclasses.field(default_factory=dict)

    with pytest.raises(TypeError, match="table: no command-line flag"):
        _command(Odd)


@pytest.mark.parametrize(
    "command,cls", [(retrieve_command, RetrievalOptions), (segment_command, SegmentParams)]
)
def test_commands_take_every_field_as_a_flag(command: click.Command, cls: type) -> None:
    by_flag = {o: p for p in command.params for o in p.opts}
    for info in field_infos(cls):
        assert info.description, f"{cls.__name__}.{info.name} has no description"
        param = by_flag[flag_name(info.name)]
        assert isinstance(param, click.Option) and param.help is not None
        assert param.help.startswith(info.description)
        assert param.default == info.default
