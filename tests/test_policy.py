"""The transformer-GMM policy: the mixture likelihood, windows, overfitting, rollouts."""

from __future__ import annotations

import math
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from collage.data.episode import Dataset
from collage.policy.config import (
    OptimConfig,
    TrainConfig,
    TrainDataConfig,
    TrainRunConfig,
    model_profile,
)
from collage.policy.encoders import ImageEncoder, ResNet18GN
from collage.policy.gmm import GMMHead, GMMParams, gmm_log_prob, gmm_mode_mean
from collage.policy.rollout import load_policy
from collage.policy.train import train_final
from collage.policy.windows import Normalizer, WindowSource, build_store
from policy_synth import TEXT_DIM, hash_text_encoder, reach_dataset, reach_episode


def test_gmm_log_prob_matches_closed_form() -> None:
    rng = np.random.default_rng(0)
    b, h, m, a = 3, 2, 2, 3
    logits = rng.normal(size=(b, h, m))
    means = rng.uniform(-0.9, 0.9, size=(b, h, m, a))
    scales = rng.uniform(0.1, 0.8, size=(b, h, m, a))
    x = rng.uniform(-1, 1, size=(b, h, a))
    params = GMMParams(*(torch.tensor(v) for v in (logits, means, scales)))
    got = gmm_log_prob(params, torch.tensor(x)).numpy()
    # By hand: p(x) = Σ_k π_k Π_d N(x_d; μ_kd, σ_kd), π = softmax(logits).
    pi = np.exp(logits) / np.exp(logits).sum(-1, keepdims=True)
    z = (x[:, :, None, :] - means) / scales
    pdf = np.exp(-0.5 * z**2) / (scales * np.sqrt(2 * np.pi))
    dens = np.prod(pdf, axis=-1)
    want = np.log((pi * dens).sum(-1))
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10)
    # One mode with unit scale at 0: the standard normal log-density of the point.
    one = GMMParams(torch.zeros(1, 1, 1), torch.zeros(1, 1, 1, 2), torch.ones(1, 1, 1, 2))
    val = float(gmm_log_prob(one, torch.tensor([[[0.3, -0.4]]])))
    assert val == pytest.approx(-math.log(2 * math.pi) - 0.5 * 0.25)


def test_gmm_head_squashes_means_and_bounds_scales() -> None:
    head = GMMHead(8, action_dim=3, modes=5, min_std=1e-2)
    params = head(torch.randn(4, 6, 8) * 100)
    assert params.logits.shape == (4, 6, 5)
    assert params.means.shape == params.scales.shape == (4, 6, 5, 3)
    assert params.means.abs().max() <= 1.0 and params.scales.min() >= 1e-2
    assert gmm_mode_mean(params).shape == (4, 6, 3)


def test_resnet18_groupnorm_and_image_encoder_shapes() -> None:
    trunk = ResNet18GN(width=16)
    convs = [
        m for m in trunk.modules() if isinstance(m, torch.nn.Conv2d) and m.kernel_size != (1, 1)
    ]
    assert len(convs) == 17  # stem + 8 blocks × 2: ResNet-18 without its classifier
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in trunk.modules())
    assert trunk(torch.zeros(2, 3, 64, 64)).shape == (2, 128, 2, 2)
    enc = ImageEncoder(width=16, keypoints=8, out_dim=10)
    assert enc(torch.zeros(5, 64, 64, 3, dtype=torch.uint8)).shape == (5, 10)


def test_windows_repeat_edge_frames() -> None:
    ds = Dataset([reach_episode("a", 0, t=6), reach_episode("b", 1, t=4)])
    store = build_store([ds], ("state",), (), 0, progress=False)
    norm = Normalizer.fit(store.low_dim, store.actions)
    src = WindowSource(store, norm, hash_text_encoder(store.instructions), 3, 4)
    batch = src.gather(np.array([0, 5, 6]))
    low = norm.obs(store.low_dim)
    act = norm.act(store.actions)
    # Anchor 0: history = frame 0 three times; anchor 6 is the first frame of episode b.
    np.testing.assert_array_equal(batch.low_dim[0], low[[0, 0, 0]])
    np.testing.assert_array_equal(batch.low_dim[2], low[[6, 6, 6]])
    np.testing.assert_array_equal(batch.low_dim[1], low[[3, 4, 5]])
    # Anchor 5 is episode a's last frame: its chunk repeats the last action.
    np.testing.assert_array_equal(batch.actions[1], act[[5, 5, 5, 5]])
    np.testing.assert_array_equal(batch.actions[2], act[[6, 7, 8, 9]])
    np.testing.assert_allclose(norm.unact(act), store.actions, atol=1e-6)


def _tiny_run(out: str, steps: int, **train: int) -> TrainRunConfig:
    model = model_profile(
        "cpu", text_dim=TEXT_DIM, embed_dim=64, num_layers=2, lowdim_hidden=64, dropout=0.0
    )
    return TrainRunConfig(
        out=out,
        data=TrainDataConfig(mode="target", target="synthetic"),
        model=model,
        optim=OptimConfig(lr=2e-3, warmup_steps=20, l2=1e-5),
        train=TrainConfig(steps=steps, batch_size=32, seed=3, **train),
    )


def test_policy_overfits_a_tiny_dataset_and_reproduces_it(tmp_path) -> None:
    ds = reach_dataset(2, seed=7, t=15)
    run = _tiny_run(str(tmp_path / "run"), steps=300, log_every=10, checkpoint_every=1000)
    path = train_final(run, ds, text_encoder=hash_text_encoder, progress=False)
    import json

    lines = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [m["step"] for m in lines] == list(range(10, 301, 10))
    assert lines[-1]["nll"] < lines[0]["nll"] - 10
    assert all(m["loss"] >= m["nll"] for m in lines)  # the l2 term is non-negative

    policy = load_policy(path, text_encoder=hash_text_encoder)
    assert policy.cameras == ()
    errors = []
    for ep in ds:
        history: list[dict[str, np.ndarray]] = []
        for t in range(len(ep) - 5):
            history.append({"state": ep.low_dim["state"][t]})
            chunk = policy(history, ep.instruction)
            assert chunk.shape == (5, 2)
            errors.append(np.abs(chunk - ep.actions[t : t + 5]).max())
    scale = np.abs(np.concatenate([ep.actions for ep in ds])).max()
    assert np.median(errors) < 0.1 * scale, (np.median(errors), scale)

    # Start-of-episode padding: one observation equals it repeated frame_stack times.
    obs = {"state": ds[0].low_dim["state"][0]}
    instr = ds[0].instruction
    np.testing.assert_array_equal(policy([obs], instr), policy([obs] * 5, instr))
    # Picklable for evaluator workers, and the copy acts the same.
    clone = pickle.loads(pickle.dumps(policy))
    clone.reset()
    np.testing.assert_allclose(clone([obs], ds[0].instruction), policy([obs], ds[0].instruction))


def test_policy_with_a_camera_trains_and_rolls_out(tmp_path) -> None:
    ds = reach_dataset(2, seed=1, t=8, camera=True)
    model = model_profile(
        "cpu",
        text_dim=TEXT_DIM,
        embed_dim=32,
        num_layers=1,
        lowdim_hidden=32,
        resnet_width=16,
        cameras=("front",),
        obs_keys=(),
        image_size=32,
    )
    run = TrainRunConfig(
        out=str(tmp_path / "cam"),
        data=TrainDataConfig(mode="target", target="synthetic"),
        model=model,
        optim=OptimConfig(lr=1e-3, warmup_steps=0),
        train=TrainConfig(steps=4, batch_size=4, log_every=1, checkpoint_every=100),
    )
    path = train_final(run, ds, text_encoder=hash_text_encoder, progress=False)
    policy = load_policy(path, text_encoder=hash_text_encoder)
    assert policy.cameras == ("front",)
    frame = ds[0].cameras["front"].rgb[0]  # 16×16 in the data, resized to 32 like training
    out = policy([{"image/front": frame}], ds[0].instruction)
    assert out.shape == (5, 2) and np.isfinite(out).all()


def test_unseen_instruction_without_encoder_is_a_clear_error(tmp_path) -> None:
    from collage.errors import UserError

    ds = reach_dataset(1, t=6)
    run = _tiny_run(str(tmp_path / "r"), steps=2, log_every=1, checkpoint_every=100)
    path = train_final(
        run, ds, text_encoder=hash_text_encoder, text_encoder_name="", progress=False
    )
    policy = load_policy(path)
    obs = {"state": ds[0].low_dim["state"][0]}
    assert policy([obs], ds[0].instruction).shape == (5, 2)  # cached from training
    with pytest.raises(UserError, match="not seen in training"):
        policy([obs], "an instruction never seen")


SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


def test_real_robomimic_lift_trains_with_a_camera_and_rolls_out(tmp_path) -> None:
    path = SHARED / "robomimic_lift"
    if not path.exists():
        pytest.skip(f"real test data not found at {path}")
    from collage.data import open_dataset

    ds = open_dataset(path)
    ds = Dataset([ds[i] for i in range(2)], path=str(path))
    model = model_profile(
        "cpu",
        text_dim=TEXT_DIM,
        embed_dim=32,
        num_layers=1,
        lowdim_hidden=32,
        resnet_width=16,
        obs_keys=("ee_pos", "robot0_gripper_qpos", "object"),
        cameras=("agentview",),
        image_size=64,
    )
    run = TrainRunConfig(
        out=str(tmp_path / "lift"),
        data=TrainDataConfig(mode="target", target=str(path)),
        model=model,
        optim=OptimConfig(lr=1e-3, warmup_steps=0),
        train=TrainConfig(steps=3, batch_size=8, log_every=1, checkpoint_every=100),
    )
    policy = load_policy(train_final(run, ds, text_encoder=hash_text_encoder, progress=False))
    ep = ds[0]
    obs = {
        "ee_pos": ep.ee_pos[0],
        "robot0_gripper_qpos": ep.low_dim["robot0_gripper_qpos"][0],
        "object": ep.low_dim["object"][0],
        "image/agentview": ep.cameras["agentview"].rgb[0],  # 84² in the file
    }
    chunk = policy([obs], ep.instruction)
    assert chunk.shape == (5, 7) and np.isfinite(chunk).all()
    from collage.policy.interface import ObservationError

    with pytest.raises(ObservationError, match="missing 'robot0_gripper_qpos', 'object'"):
        policy([{"ee_pos": ep.ee_pos[0]}], ep.instruction)
    # the recorded camera resolution is the training data's: another is refused
    small = {**obs, "image/agentview": ep.cameras["agentview"].rgb[0][:64, :64]}
    with pytest.raises(
        ObservationError, match=r"image/agentview.*\(84, 84, 3\), got \(64, 64, 3\)"
    ):
        policy([small], ep.instruction)


def test_retrieved_windows_anchor_on_the_match_and_read_the_padding() -> None:
    win = reach_episode("visual/demo_3/4-8", 0, t=4 + 3 + 2)  # pad 3 before, match 4, pad 2
    win.attrs.update(pad_before=3, pad_after=2)
    whole = reach_episode("demo_0", 1, t=5)
    store = build_store([Dataset([whole]), Dataset([win])], ("state",), (), 0, progress=False)
    np.testing.assert_array_equal(store.frames_of_sources([0]), np.arange(5))
    np.testing.assert_array_equal(store.frames_of_sources([1]), np.arange(5 + 3, 5 + 7))
    norm = Normalizer.fit(store.low_dim, store.actions)
    src = WindowSource(store, norm, hash_text_encoder(store.instructions), 3, 4)
    batch = src.gather(np.array([8, 11]))
    low, act = norm.obs(store.low_dim), norm.act(store.actions)
    np.testing.assert_array_equal(batch.low_dim[0], low[[6, 7, 8]])  # real context frames
    np.testing.assert_array_equal(batch.actions[1], act[[11, 12, 13, 13]])
