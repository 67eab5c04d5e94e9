"""New options never move old keys: a field added with `keyed_unless_default` to a config
dataclass a stage holds (here `[retrieval]`'s RetrievalOptions) leaves every golden key
where it was, and moves the keys of the stages that use it once it is set."""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import pytest
from pydantic import Field

import collage.experiment.config as config_module
from collage.retrieval.kinds import RetrievalOptions
from collage.settings import keyed_unless_default, settings

sys.path.insert(0, str(Path(__file__).resolve().parent / "golden"))

from dry_run_keys import GOLDEN, planned_keys


@settings
@dataclass(frozen=True)
class OptionsWithANewKeyedField(RetrievalOptions):
    """`[retrieval]` as it would be after "Adding an option" (docs/architecture.md)."""

    new_option: Annotated[int, Field(ge=0, description="A new option.")] = keyed_unless_default(7)


@settings
@dataclass(frozen=True)
class OptionsWithANewPlainField(RetrievalOptions):
    """The same option added without `keyed_unless_default`: the control."""

    new_option: Annotated[int, Field(ge=0, description="A new option.")] = 7


def _moved(golden: dict[str, dict[str, str]], keys: dict[str, dict[str, str]]) -> set[str]:
    return {
        label.split(" ")[0]
        for config, rows in keys.items()
        for label, key in rows.items()
        if golden[config][label] != key
    }


def test_a_nested_option_with_its_default_moves_no_golden_key(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    golden = json.loads(GOLDEN.read_text())
    monkeypatch.setattr(config_module, "RetrievalOptions", OptionsWithANewKeyedField)
    keys = planned_keys()
    assert _moved(golden, keys) == set()
    # the control: the same field without keyed_unless_default moves the retrieve stages
    monkeypatch.setattr(config_module, "RetrievalOptions", OptionsWithANewPlainField)
    assert "retrieve" in _moved(golden, planned_keys())


def test_a_nested_option_set_off_its_default_is_part_of_the_key() -> None:
    from collage.experiment.stages.retrieval import Retrieve

    def stage(options: RetrievalOptions) -> Retrieve:
        return Retrieve("visual", "visual", "sdtw", options, frame_stack=2, action_chunk=2)

    plain = stage(RetrievalOptions()).params()
    assert stage(OptionsWithANewKeyedField()).params() == plain
    assert stage(OptionsWithANewKeyedField(new_option=8)).params()["options"]["new_option"] == 8


def _demo_keys(*overrides: str) -> dict[str, str]:
    """{"<kind> <label>": key} of the demo's plan with `--set` overrides."""
    import tempfile

    from collage.experiment.config import parse_config
    from collage.experiment.demo import DEMO_CONFIG
    from collage.experiment.runner import Runner

    cfg = parse_config(DEMO_CONFIG, "<demo config>", overrides=list(overrides))
    with tempfile.TemporaryDirectory() as tmp:
        runner = Runner(cfg, Path(tmp) / "demo")
        runner.validate()
        rows: dict[str, str] = {}
        for node in runner.plan().graph:
            label = f"{node.kind} {node.label.text()}".strip()
            while label in rows:
                label += "'"
            rows[label] = node.key
    return rows


@pytest.mark.parametrize(
    "override", ["weighting.temperature=10.0", 'weighting.score_scale="per-dimension"']
)
def test_weigh_only_options_reuse_every_reference_policy(override: str) -> None:
    """Another temperature or score scale is a softmax over the same scores: the reference
    stages keep their keys, the weigh stages (and what trains on their weights) move."""
    before, after = _demo_keys(), _demo_keys(override)
    kinds = {label.split(" ")[0] for label in before if before[label] != after.get(label)}
    assert "reference" not in kinds and "weigh" in kinds
    assert kinds <= {"weigh", "train", "evaluate"}
