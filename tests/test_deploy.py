"""Checkpoints a robot can use: safetensors + JSON, the recorded interface, observations
checked against it, the legacy pickle refused (and converted only when asked), and
`load_policy` / `collage policy show` finding a policy from any of the folders a user has."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from collage.cli import main
from collage.data.episode import Dataset
from collage.errors import UserError
from collage.policy.catalog import PolicyOutput, RunOutputs, resolve_policy
from collage.policy.checkpoint import SPEC_FILE, WEIGHTS_FILE, load_checkpoint
from collage.policy.config import (
    OptimConfig,
    TrainConfig,
    TrainDataConfig,
    TrainRunConfig,
    model_profile,
)
from collage.policy.interface import ObservationError
from collage.policy.rollout import load_policy
from collage.policy.train import train_final
from policy_synth import TEXT_DIM, hash_text_encoder, reach_episode


def _dataset() -> Dataset:
    eps = [reach_episode(f"demo_{i}", i, t=12, camera=True) for i in range(2)]
    for ep in eps:
        ep.low_dim["gripper"] = np.zeros((len(ep), 1), np.float32)
    return Dataset(
        eps, path="synthetic", meta={"fps": 20.0, "fps_source": "test", "action_key": "actions"}
    )


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("deploy") / "run"
    model = model_profile(
        "cpu",
        text_dim=TEXT_DIM,
        embed_dim=16,
        num_layers=1,
        lowdim_hidden=16,
        resnet_width=16,
        obs_keys=("state", "gripper"),
        cameras=("front",),
        image_size=16,
    )
    run = TrainRunConfig(
        out=str(out),
        data=TrainDataConfig(mode="target", target="synthetic"),
        model=model,
        optim=OptimConfig(lr=1e-3, warmup_steps=0),
        train=TrainConfig(steps=4, batch_size=4, checkpoint_every=100),
    )
    return train_final(run, _dataset(), text_encoder=hash_text_encoder, progress=False)


def _obs(ds: Dataset, t: int = 0) -> dict[str, np.ndarray]:
    ep = ds[0]
    return {
        "state": ep.low_dim["state"][t],
        "gripper": ep.low_dim["gripper"][t],
        "image/front": np.asarray(ep.cameras["front"].rgb[t]),
    }


def test_the_checkpoint_is_safetensors_and_json_and_records_the_interface(trained: Path) -> None:
    from safetensors.torch import load_file

    assert sorted(p.name for p in trained.iterdir() if p.is_file()) == [
        "config.json",
        "metrics.jsonl",
        WEIGHTS_FILE,
        SPEC_FILE,
    ]
    doc = json.loads((trained / SPEC_FILE).read_text())  # plain JSON: nothing executes
    assert doc["format"] == "collage-policy/2" and doc["step"] == 4
    tensors = load_file(trained / WEIGHTS_FILE)
    assert tensors and all(isinstance(v, torch.Tensor) for v in tensors.values())
    iface = doc["interface"]
    assert iface["observation"] == {
        "state": {"shape": [4], "dtype": "float32"},
        "gripper": {"shape": [1], "dtype": "float32"},
    }
    assert iface["cameras"]["front"]["shape"] == [16, 16, 3]
    assert iface["cameras"]["front"]["orientation"] == "as-stored"
    assert iface["action"] == {"dim": 2, "key": "actions", "names": None}
    assert iface["fps"] == 20.0 and iface["action_chunk"] == 5 and iface["frame_stack"] == 5
    assert iface["instructions"] == ["reach the goal"]
    assert set(iface["training_data"]) == {"target"}
    assert iface["collage_version"]
    # normalisation statistics travel in the spec
    assert set(doc["policy"]["norm"]) >= {"obs_mean", "obs_std", "act_low", "act_high"}


def test_wrong_observations_are_refused_naming_the_key(trained: Path) -> None:
    ds = _dataset()
    policy = load_policy(trained, text_encoder=hash_text_encoder)
    good = _obs(ds)
    assert policy([good], "reach the goal").shape == (5, 2)
    cases = {
        "missing 'gripper' \\(the policy reads state, gripper, image/front; got image/front, "
        "state\\)": {k: v for k, v in good.items() if k != "gripper"},
        r"\['state'\]: expected shape \(4,\), got \(3,\)": {**good, "state": good["state"][:3]},
        r"\['state'\]: expected numbers": {**good, "state": np.array(["a", "b", "c", "d"])},
        r"\['gripper'\]: holds NaN": {**good, "gripper": np.array([np.nan], np.float32)},
        r"missing 'image/front'": {k: v for k, v in good.items() if k != "image/front"},
        r"\['image/front'\]: expected a uint8 image \(16, 16, 3\), got float32": {
            **good,
            "image/front": good["image/front"].astype(np.float32),
        },
        r"\['image/front'\]: expected an RGB frame of shape \(16, 16, 3\), got \(32, 32, 3\)": {
            **good,
            "image/front": np.zeros((32, 32, 3), np.uint8),
        },
    }
    for message, obs in cases.items():
        with pytest.raises(ObservationError, match=message):
            policy([good, obs], "reach the goal")
    with pytest.raises(ObservationError, match="expected a mapping"):
        policy([[1, 2, 3]], "reach the goal")  # type: ignore[list-item]


def test_a_legacy_pickle_is_refused_and_converted_only_on_request(
    trained: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ckpt = load_checkpoint(trained)
    legacy = tmp_path / "old" / "policy.pt"
    legacy.parent.mkdir()
    torch.save(
        {
            "format": "collage-policy/1",
            "policy": ckpt.policy,
            "model": ckpt.model,
            "step": ckpt.step,
            "config_digest": ckpt.config_digest,
        },
        legacy,
    )
    for source in (legacy, legacy.parent):
        with pytest.raises(UserError, match=r"collage policy upgrade .*policy\.pt NEW_FOLDER"):
            load_policy(source)
    new = tmp_path / "new"
    assert main(["policy", "upgrade", str(legacy), str(new)]) == 0
    assert main(["policy", "upgrade", str(legacy), str(new)]) == 2  # never overwritten
    assert "already exists" in capsys.readouterr().err
    ds = _dataset()
    a = load_policy(trained, text_encoder=hash_text_encoder)([_obs(ds)], "reach the goal")
    converted = load_policy(new, text_encoder=hash_text_encoder)
    np.testing.assert_array_equal(converted([_obs(ds)], "reach the goal"), a)
    assert converted.interface["observation_width"] == 5  # per-key shapes were not recorded
    with pytest.raises(ObservationError, match="hold 4 numbers, the policy reads 5"):
        converted([{**_obs(ds), "gripper": np.zeros(0, np.float32)}], "reach the goal")


def test_load_policy_finds_the_checkpoint_from_any_folder(trained: Path, tmp_path: Path) -> None:
    assert resolve_policy(trained) == trained
    assert resolve_policy(trained / SPEC_FILE) == trained
    assert resolve_policy(trained / WEIGHTS_FILE) == trained
    stage = tmp_path / "stage"  # a train stage folder: policy/ inside it
    stage.mkdir()
    (stage / "policy").symlink_to(trained)
    assert resolve_policy(stage) == stage / "policy"
    with pytest.raises(UserError, match="no such checkpoint"):
        resolve_policy(tmp_path / "nowhere")
    with pytest.raises(UserError, match="not a policy checkpoint"):
        resolve_policy(tmp_path)
    with pytest.raises(UserError, match=r"not an experiment run folder .* so --task, --method"):
        resolve_policy(trained, task="x", method="bc")


def _entry(task: str, method: str, seed: int, checkpoint: str) -> PolicyOutput:
    return PolicyOutput(
        task=task,
        method=method,
        seed=seed,
        mixing="target",
        checkpoint=checkpoint,
        link="copy",
        stage="",
        target="",
    )


def test_a_run_folder_lists_its_choices_in_one_line(
    trained: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "run"
    for name in ("a", "b"):
        dst = run / "policies" / "lift" / f"{name}-seed0"
        dst.mkdir(parents=True)
        for f in (WEIGHTS_FILE, SPEC_FILE):
            (dst / f).write_bytes((trained / f).read_bytes())
    RunOutputs(
        "run",
        [
            _entry("lift", "bc", 0, "policies/lift/a-seed0"),
            _entry("lift", "collage", 0, "policies/lift/b-seed0"),
        ],
    ).save(run)
    assert resolve_policy(run, method="collage") == (run / "policies/lift/b-seed0").resolve()
    with pytest.raises(
        UserError,
        match=r"2 policies match; choose with --method \(has: "
        r"lift/bc-seed0, lift/collage-seed0\)",
    ):
        resolve_policy(run)
    with pytest.raises(UserError, match="no policy for seed=3; it has: lift/bc-seed0"):
        resolve_policy(run, seed=3)
    assert main(["policy", "show", str(run), "--method", "bc"]) == 0
    out = capsys.readouterr().out
    assert "observation  state: float32 (4,)" in out and "fps          20" in out
    assert "camera       image/front: uint8 (16, 16, 3)" in out
    assert main(["policy", "show", str(run)]) == 2
    assert capsys.readouterr().err.count("\n") == 1
    # an outputs.json whose checkpoint points outside the run folder is refused
    RunOutputs("run", [_entry("lift", "bc", 0, "../../etc")]).save(run)
    with pytest.raises(UserError, match="lies outside the run folder"):
        resolve_policy(run)
