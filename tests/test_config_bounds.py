"""Every bound before work: each numeric field of every `@settings` dataclass refuses
inf, nan, -1 and 2**65 with one config error naming its key (or accepts the value where
it is legitimately valid), and an experiment config with such a value stops at the
config check, before any stage."""

from __future__ import annotations

import dataclasses
import math
import typing
from pathlib import Path
from typing import Any

import pytest

import collage.experiment.config
import collage.features.registry  # registers every encoder's Config
import collage.policy.config
import collage.retrieval.kinds
from collage.commands.settings_options import _split
from collage.errors import UserError
from collage.settings import SETTINGS, max_threads, validate

BAD: tuple[Any, ...] = (math.inf, -math.inf, math.nan, -1, 2**65)

# (class name, field) → the values of BAD it accepts, and why each is legitimate.
LEGITIMATE: dict[tuple[str, str], tuple[Any, ...]] = {
    ("RetrievalOptions", "language_threshold"): (-1,),  # cosine's floor: keep every match
    ("ReferenceConfig", "temperature"): (2**65,),  # softmax(S / T) → uniform weights
    ("SegmentParams", "epsilon"): (2**65,),  # every step a pause: segments by min_length
    ("SegmentSection", "epsilon"): (2**65,),  # the same field, in the experiment config
    ("OptimConfig", "grad_clip"): (2**65,),  # a clip never reached
    ("TrainDataConfig", "weight_values"): (2**65,),  # relative weights, normalized
}

# A valid table for the classes whose required fields or cross-field checks need one.
BASE: dict[str, dict[str, Any]] = {
    "collage.policy.config.TrainDataConfig": {
        "mode": "weighted",
        "target": "t.hdf5",
        "retrieved": ["a.hdf5"],
        "weight_values": [1.0],
    },
}


def _numeric(tp: Any) -> bool:
    base, _, _ = _split(tp)
    return base in (int, float)


def _cases() -> list[tuple[str, str, Any]]:
    """(class, field, value) for every numeric field, scalar or inside a tuple."""
    out = []
    for name, cls in sorted(SETTINGS.items()):
        if not name.startswith("collage."):
            continue  # classes the project's own tests define
        hints = typing.get_type_hints(cls, include_extras=True)
        for f in dataclasses.fields(cls):
            base, _, _ = _split(hints[f.name])
            if typing.get_origin(base) is tuple:
                items = typing.get_args(base)
                default = f.default if f.default is not dataclasses.MISSING else ()
                for i, item in enumerate(items):
                    if item is Ellipsis or not _numeric(item):
                        continue
                    for v in BAD:
                        if items[-1] is Ellipsis:
                            out.append((name, f.name, (v,)))
                        else:  # a fixed-length tuple: one position replaced
                            out.append((name, f.name, (*default[:i], v, *default[i + 1 :])))
            elif _numeric(hints[f.name]):
                out.extend((name, f.name, v) for v in BAD)
    return out


CASES = _cases()


def test_the_walk_sees_every_config() -> None:
    names = {c[0].rsplit(".", 1)[1] for c in CASES}
    for expected in (
        "RunConfig",
        "MetaWorldDataConfig",
        "SegmentParams",
        "RetrievalOptions",
        "ReferenceConfig",
        "ModelConfig",
        "OptimConfig",
        "TrainConfig",
        "EvalConfig",
        "StageResources",
        "EfficientNetConfig",
        "PointNetConfig",
        "FlowAEConfig",
    ):
        assert expected in names, expected
    assert len(CASES) > 300


@pytest.mark.parametrize(("name", "key", "value"), CASES, ids=lambda v: str(v)[-40:])
def test_every_numeric_field_is_bounded(name: str, key: str, value: Any) -> None:
    cls = SETTINGS[name]
    table = {**BASE.get(name, {}), key: value}
    scalar = value if not isinstance(value, tuple) else next(v for v in value if v in BAD)
    accepted = LEGITIMATE.get((cls.__name__, key), ())
    try:
        validate(cls, table, "c.toml: [t]")
    except UserError as err:
        assert f"c.toml: [t].{key}" in str(err) or f"{key} " in str(err), str(err)
        assert "\n" not in str(err)
        assert not any(v is scalar or v == scalar for v in accepted), f"{key}={value} refused"
        return
    assert any(v == scalar for v in accepted), f"{name}.{key} = {value!r} accepted"


MINIMAL = """
[run]
methods = ["bc"]
[data]
source = "metaworld"
prior_tasks = ["reach-v2"]
target_tasks = ["push-v2"]
[policy]
profile = "cpu"
"""


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("weighting.temperature=inf", "[weighting].temperature: must be a finite number"),
        ("segment.epsilon=inf", "[segment].epsilon: must be a finite number"),
        ("policy.optim.lr=inf", "[policy].optim.lr: must be a finite number"),
        ("policy.optim.lr=nan", "[policy].optim.lr: must be a finite number"),
        ("features.visual.image_size=100000", "[features.visual].image_size: must be <= 4096"),
        ("resources.train.threads=100000", "[resources.train].threads: must be <="),
        ("run.seeds=[4294967296]", "[run].seeds[0]: must be < 4294967296"),
        ("eval.seed=-1", "[eval].seed: must be >= 0"),
        ("policy.train.steps=36893488147419103232", "[policy].train.steps: must be <="),
    ],
)
def test_an_experiment_value_out_of_range_stops_at_the_config_check(
    override: str, message: str
) -> None:
    with pytest.raises(UserError) as err:
        collage.experiment.config.parse_config(MINIMAL, "exp.toml", overrides=[override])
    assert message in str(err.value)


def test_images_times_batch_beyond_the_machine_memory_are_refused() -> None:
    big = [
        "policy.model.cameras=['corner']",
        "policy.model.image_size=4096",
        "policy.train.batch_size=100000",
    ]
    with pytest.raises(UserError, match=r"\[policy.train\].batch_size: 4096x4096 images need"):
        collage.experiment.config.parse_config(MINIMAL, "exp.toml", overrides=big)
    small = [big[0], "policy.model.image_size=256", "policy.train.batch_size=1"]
    collage.experiment.config.parse_config(MINIMAL, "exp.toml", overrides=small)
    train = {"data": {"mode": "target", "target": "t.hdf5"}, "model": {"cameras": ["a"]}}
    train["model"]["image_size"] = 4096  # type: ignore[index]
    train["train"] = {"batch_size": 100000}
    with pytest.raises(UserError, match=r"t.toml: \[train\].batch_size"):
        collage.policy.config.run_config_from_mapping(train, "t.toml")


def test_threads_are_bounded_by_a_multiple_of_the_cores() -> None:
    ok = collage.experiment.config.StageResources(threads=max_threads())
    assert ok.threads == max_threads()
    with pytest.raises(UserError, match=r"threads: must be <= \d+ \(8 x this machine's"):
        validate(collage.experiment.config.StageResources, {"threads": max_threads() + 1}, "c")


def test_a_bad_value_is_one_line_and_exit_code_2_at_the_cli(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from collage.cli import main

    cfg = tmp_path / "exp.toml"
    cfg.write_text(MINIMAL)
    argv = ["run", str(cfg), "--run-dir", str(tmp_path / "run"), "--dry-run"]
    assert main([*argv, "--set", "weighting.temperature=inf"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert "[weighting].temperature: must be a finite number" in err
    assert not (tmp_path / "run").exists()
