"""One home per option: every command's flags that set a config field are that field's,
generated from its dataclass, with the field's name, bounds and description."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import click
import pytest

from collage.cli import cli, main
from collage.commands.settings_options import COUNT_MAX, _bound_text, field_infos, flag_name
from collage.data.options import ReaderKeys, Selection
from collage.experiment.config import DataEntry, FilesDataConfig
from collage.policy.config import ModelConfig, ReferenceConfig, TrainConfig
from collage.retrieval.kinds import RetrievalOptions
from collage.retrieval.segment import SegmentParams

# command → the dataclasses whose fields are its flags (and the fields it leaves to --set)
HOMES: dict[str, list[tuple[type, tuple[str, ...]]]] = {
    "segment": [(SegmentParams, ())],
    "retrieve": [(SegmentParams, ()), (RetrievalOptions, ())],
    "weigh": [(ReferenceConfig, ("score_epochs",))],
    "train": [(TrainConfig, ())],
}
# flags that are one field of a dataclass the command takes only in part
PARTIAL: dict[str, list[tuple[type, str]]] = {
    "retrieve": [(ModelConfig, "frame_stack"), (ModelConfig, "action_chunk")],
}
# commands whose runs draw progress bars
PROGRESS = (
    "info",
    "convert",
    "embed",
    "segment",
    "retrieve",
    "weigh",
    "train",
    "export",
    "run",
    "demo",
    "generate metaworld",
    "generate libero",
    "bench sdtw",
)


def _commands(group: click.Group = cli, prefix: str = "") -> Iterator[tuple[str, click.Command]]:
    for name, command in group.commands.items():
        if isinstance(command, click.Group):
            yield from _commands(command, f"{prefix}{name} ")
        else:
            yield f"{prefix}{name}", command


COMMANDS = dict(_commands())
# every command that opens a dataset takes the reader flags: [data]'s keys and an entry's
for _name, _command in COMMANDS.items():
    if any("--no-cameras" in p.opts for p in _command.params):
        HOMES.setdefault(_name, []).extend([(ReaderKeys, ()), (Selection, ())])


def _cases() -> list[tuple[str, type, str]]:
    out = [
        (cmd, cls, info.name)
        for cmd, homes in HOMES.items()
        for cls, exclude in homes
        for info in field_infos(cls)
        if info.name not in exclude
    ]
    return out + [(cmd, cls, name) for cmd, pairs in PARTIAL.items() for cls, name in pairs]


@pytest.mark.parametrize(("command", "cls", "name"), _cases())
def test_a_flag_is_its_fields_name_bounds_and_help(command: str, cls: type, name: str) -> None:
    info = next(i for i in field_infos(cls) if i.name == name)
    by_flag = {o: p for p in COMMANDS[command].params for o in p.opts}
    assert flag_name(name) in by_flag, f"{command}: no {flag_name(name)} for {cls.__name__}.{name}"
    param = by_flag[flag_name(name)]
    assert isinstance(param, click.Option) and param.help
    assert info.description, f"{cls.__name__}.{name} has no description"
    assert param.help.startswith(info.description)
    for key, value in info.bounds.items():
        if value != COUNT_MAX:
            assert _bound_text(key, value) in param.help, (name, param.help)


def test_the_reader_flags_and_the_data_table_are_one_dataclass() -> None:
    readers = {c for c, homes in HOMES.items() if (ReaderKeys, ()) in homes}
    assert {"info", "convert", "embed", "segment", "retrieve", "weigh", "train"} <= readers
    assert issubclass(FilesDataConfig, ReaderKeys) and issubclass(DataEntry, Selection)


def test_no_command_declares_a_configs_flag_by_hand() -> None:
    """A flag named like a field of a command's dataclasses is the generated one (so its
    bounds cannot drift): its help starts with the field's description."""
    for command, homes in HOMES.items():
        fields = {flag_name(i.name): i for cls, _ in homes for i in field_infos(cls)}
        for param in COMMANDS[command].params:
            for opt in param.opts:
                if opt in fields and fields[opt].description:
                    assert (param.help or "").startswith(fields[opt].description), (command, opt)


@pytest.mark.parametrize("command", PROGRESS)
def test_every_command_with_progress_takes_quiet(command: str) -> None:
    opts = {o for p in COMMANDS[command].params for o in p.opts}
    assert {"-q", "--quiet"} <= opts, command


def test_help_holds_no_developer_notes(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["retrieve", "--help"]) == 0
    assert "Long only by its signature" not in capsys.readouterr().out


def test_retrieve_refuses_a_frame_stack_the_policy_refuses(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["retrieve", "--prior", "p", "--target", "t", "--modality", "visual"]
    args += ["--cache", str(tmp_path / "c"), "--out", str(tmp_path / "m.parquet")]
    assert main([*args, "--frame-stack", "0"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "frame_stack: must be >= 1, got 0" in err
