"""Extending the registries as docs/architecture.md lists it, and nothing else.

A new modality (per-frame end-effector position + one value of each named low-dim key,
S-DTW), with its encoder family, its encoder and a need that reads the encoder's options,
and a new baseline (D_target ∪ a random prior subset as large as the proprio set: a new
mixing and a method) are registered through the registration API only; a tiny config
then runs through the stage graph with both, and a dataset without the key the encoder
reads stops before any stage runs.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from collage import modalities
from collage.cli import main
from collage.data import write_robomimic
from collage.data.episode import Dataset, Episode
from collage.experiment import methods
from collage.experiment.methods import METHODS, Method, RetrievedSet, register_method
from collage.features import base as features_base
from collage.features import registry as features_registry
from collage.features.registry import register_encoder
from collage.modalities import (
    MODALITIES,
    Family,
    Modality,
    Need,
    register_family,
    register_modality,
    register_need,
)
from collage.policy import mixing as mixing_mod
from collage.policy.mixing import Mixing, register_mixing
from collage.settings import settings
from test_data_robomimic import make_episode
from test_run_cli import TINY


@settings
@dataclass(frozen=True)
class ProprioConfig:
    keys: tuple[str, ...] = ("joint_pos",)


class ProprioEncoder(features_base.Encoder):
    """ee_pos and the first value of each low-dim key in `keys`, per frame."""

    name = "proprio-raw"
    family = "proprio"
    Config = ProprioConfig

    @property
    def dim(self) -> int:
        return 3 + len(self.config.keys)

    def weights_hash(self) -> str:
        return "none"

    def prepare(
        self, episode: Episode, cameras: Sequence[str] | None, start: int, stop: int
    ) -> np.ndarray:
        cols = [episode.ee_pos[start:stop]]
        cols += [np.asarray(episode.low_dim[k][start:stop])[:, :1] for k in self.config.keys]
        return np.concatenate(cols, axis=1).astype(np.float32)[:, None]

    def forward(self, batch: np.ndarray) -> np.ndarray:
        return np.asarray(batch, dtype=np.float32)


def _prior_sample(
    target: Dataset, retrieved: Sequence[Dataset], prior: Dataset | None
) -> list[Dataset]:
    """Target ∪ random prior episodes, at least as many frames as the first set."""
    assert prior is not None
    want = sum(len(ep) for ep in retrieved[0])
    chosen, frames = [], 0
    for i in np.random.default_rng(0).permutation(len(prior)):
        if frames >= want:
            break
        chosen.append(prior[int(i)])
        frames += len(chosen[-1])
    return [target, Dataset(chosen, path=prior.path, format=prior.format, meta=prior.meta)]


@pytest.fixture()
def registered() -> Iterator[None]:
    """Register the extensions; afterwards remove them (registries are process-wide)."""
    tables: list[dict[Any, Any]] = [
        modalities._NEEDS,
        modalities._FAMILIES,
        modalities._MODALITIES,
        features_registry._ENCODERS,
        mixing_mod._MIXINGS,
        methods._REGISTERED,
    ]
    before = [dict(t) for t in tables]
    register_need(
        Need(
            "proprio-keys",
            "the low-dimensional keys its encoder reads ([features.proprio].keys)",
            lambda ep, cams, opts: all(k in ep.low_dim for k in opts["keys"]),
        )
    )
    register_family(Family("proprio", "proprio-raw", ("ee_pos", "low_dim")))
    register_encoder(ProprioEncoder)
    register_modality(
        Modality(
            "proprio",
            "Proprio",
            "proprio",
            "proprio-raw",
            "sdtw",
            ("proprio-keys",),
            False,
            "end-effector position and low-dim keys, S-DTW sub-trajectories",
            method="S-DTW sub-trajectories, proprioception",
        )
    )
    register_mixing(
        Mixing(
            "prior-sample",
            "target and a random prior subset the size of the first retrieved set, uniform",
            True,
            True,
            False,
            compose=_prior_sample,
        )
    )
    register_method(
        Method(
            "prior-sample",
            "Prior sample",
            "D_target ∪ random prior data as large as the proprio set",
            "prior-sample",
            (RetrievedSet("proprio", "proprio"),),
        )
    )
    try:
        yield
    finally:
        for table, old in zip(tables, before, strict=True):
            table.clear()
            table.update(old)


def test_registered_modality_and_baseline_run_through_the_stage_graph(
    registered: None, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # The modality brought its single-modality method; its family its default encoder.
    assert METHODS["proprio"].single == "proprio" and METHODS["proprio"].mixing == "union"
    assert features_registry.DEFAULTS["proprio"] == "proprio-raw"
    assert ProprioEncoder(ProprioConfig()).reads() == ("ee_pos", "low_dim")
    with pytest.raises(ValueError, match="registered already"):
        register_modality(MODALITIES["proprio"])
    write_robomimic(tmp_path / "prior.hdf5", [make_episode(i, t=12, rich=False) for i in range(4)])
    write_robomimic(
        tmp_path / "target.hdf5", [make_episode(10 + i, t=12, rich=False) for i in range(2)]
    )
    cfg = tmp_path / "exp.toml"
    # (No offline evaluation, which env = "none" turns on: one training per method.)
    text = TINY.format(methods='["proprio", "prior-sample"]', run_extra="")
    cfg.write_text(
        text.replace('env = "none"', 'env = "none"\noffline = false')
        + '\n[features.proprio]\nkeys = ["joint_pos"]\n'
    )
    run = ["run", str(cfg), "--run-dir", str(tmp_path / "run"), "--no-report", "--quiet"]
    assert main(run) == 0, capsys.readouterr().err
    cache = Path(os.environ["COLLAGE_CACHE"])  # the user cache (conftest: the test's own)
    records = [json.loads(p.read_text()) for p in cache.glob("*/*/_stage.json")]
    kinds = sorted(r["stage"] for r in records)
    assert kinds.count("embed") == 2 and "fit" not in kinds  # prior and target, proprio
    assert kinds.count("retrieve") == 1 and kinds.count("train") == 2
    embed = next(r for r in records if r["stage"] == "embed")
    assert embed["params"]["family"] == "proprio"
    train = {r["params"]["mixing"]: r for r in records if r["stage"] == "train"}
    assert set(train["prior-sample"]["inputs"]) == {"target", "set:proprio", "prior"}
    assert "prior" not in train["union"]["inputs"]
    groups = {
        m: json.loads((cache / "train" / r["key"] / "policy" / "config.json").read_text())["groups"]
        for m, r in train.items()
    }
    assert groups == {"prior-sample": ["prior-sample"], "union": ["union"]}


def test_a_need_sees_the_encoder_options_before_any_stage(
    registered: None, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    write_robomimic(tmp_path / "prior.hdf5", [make_episode(i, t=12, rich=False) for i in range(4)])
    write_robomimic(
        tmp_path / "target.hdf5", [make_episode(10 + i, t=12, rich=False) for i in range(2)]
    )
    cfg = tmp_path / "exp.toml"
    cfg.write_text(
        TINY.format(methods='["bc", "proprio"]', run_extra="")
        + '\n[features.proprio]\nkeys = ["gripper"]\n'
    )
    assert main(["run", str(cfg), "--run-dir", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert (
        "proprio use(s) the proprio modality, which needs the low-dimensional keys its "
        "encoder reads ([features.proprio].keys)" in err
    )
    assert not (tmp_path / "run").exists()


def test_registries_derive_from_their_entries() -> None:
    from collage.modalities import FAMILIES, NEEDS
    from collage.retrieval.kinds import RETRIEVAL_KINDS

    for m in MODALITIES.values():
        assert m.family in FAMILIES and set(m.needs) <= set(NEEDS)
        assert m.retrieval in RETRIEVAL_KINDS
        if m.method:  # every modality with a method has it, training on its set alone
            meth = METHODS[m.name]
            assert meth.single == m.name and meth.label == m.label
            assert meth.retrieved_sets() == (RetrievedSet(m.name, m.name),)
            assert not meth.mix.weighted and meth.mix.uses_sets and not meth.mix.uses_prior
    assert {n for n, meth in METHODS.items() if meth.single} == {
        m.name for m in MODALITIES.values() if m.method
    }
    for meth in METHODS.values():
        assert meth.mixing in mixing_mod.MIXINGS
        assert meth.mix.target_only == (not meth.retrieved_sets() and not meth.mix.uses_prior)
