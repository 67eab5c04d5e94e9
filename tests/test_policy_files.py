"""`collage train --config` and `weigh --config` read the experiment config's schema:
[policy] (profile, model, optim, train) and [weighting]; [reference], the old name of
[weighting], is still read with a deprecation line."""

from __future__ import annotations

import logging

import pytest

from collage.errors import UserError
from collage.policy.config import reference_setup_from_mapping, run_config_from_mapping

DATA = {"mode": "target", "target": "t.hdf5"}


def test_an_experiment_configs_sections_serve_weigh_and_train() -> None:
    doc = {
        "run": {"methods": ["bc"]},
        "retrieval": {"k": 5},
        "policy": {"profile": "cpu", "model": {"frame_stack": 3}, "train": {"steps": 7}},
        "weighting": {"epochs": 4, "temperature": 5.0},
    }
    model, _, reference = reference_setup_from_mapping(doc, "exp.toml")
    assert model.embed_dim == 128 and model.frame_stack == 3  # the cpu profile + [policy.model]
    assert (reference.epochs, reference.temperature) == (4, 5.0)
    run = run_config_from_mapping({**doc, "data": DATA}, "exp.toml")
    assert run.train.steps == 7 and run.model.frame_stack == 3 and run.profile == "cpu"


def test_the_old_reference_table_is_read_with_a_deprecation_line(
    caplog: pytest.LogCaptureFixture,
) -> None:
    with caplog.at_level(logging.WARNING):
        _, _, reference = reference_setup_from_mapping({"reference": {"epochs": 3}}, "w.toml")
    assert reference.epochs == 3
    assert "[reference] is deprecated; name the table [weighting]" in caplog.text


@pytest.mark.parametrize(
    ("doc", "message"),
    [
        ({"weighting": {"temperature": 0.0}}, r"w.toml: \[weighting\].temperature: must be > 0"),
        ({"policy": {"profiles": "cpu"}}, r"w.toml: \[policy\]: unknown key 'profiles'"),
        ({"policy": {"optim": {"lr": float("inf")}}}, r"\[optim\].lr: must be a finite number"),
    ],
)
def test_a_bad_value_names_its_table(doc: dict, message: str) -> None:
    with pytest.raises(UserError, match=message):
        reference_setup_from_mapping(doc, "w.toml")
