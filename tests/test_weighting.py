"""Reference-policy weights: the softmax, epoch scaling, and a target-like set winning."""

from __future__ import annotations

import json

import numpy as np
import pytest

from collage.errors import UserError
from collage.policy.config import OptimConfig, ReferenceConfig, model_profile
from collage.settings import validate
from collage.weighting import estimate_weights, softmax_weights, write_weights
from policy_synth import TEXT_DIM, hash_text_encoder, reach_dataset


def test_softmax_weights_and_temperature() -> None:
    w = softmax_weights([-1.0, -2.0, 0.5], temperature=2.0)
    e = np.exp(np.array([-1.0, -2.0, 0.5]) / 2)
    np.testing.assert_allclose(w, e / e.sum())
    assert softmax_weights([1000.0, 0.0], 10.0)[0] == pytest.approx(1 / (1 + np.exp(-100)))
    # A higher temperature flattens the weights.
    assert softmax_weights([0.0, 4.0], 10.0).max() < softmax_weights([0.0, 4.0], 2.0).max()


def test_score_epochs_scale_with_the_epoch_count() -> None:
    assert ReferenceConfig().scaled_score_epochs() == (60, 70, 80, 90, 100)
    assert ReferenceConfig(epochs=10).scaled_score_epochs() == (6, 7, 8, 9, 10)
    assert ReferenceConfig(epochs=200).scaled_score_epochs() == (120, 140, 160, 180, 200)
    with pytest.raises(UserError, match=r"reference\.reduction: must be 'mean' or 'sum'"):
        validate(ReferenceConfig, {"reduction": "median"}, "reference")


def test_weighting_favours_the_set_that_explains_the_target(tmp_path) -> None:
    target = reach_dataset(3, seed=100, t=12)
    retrieved = {
        "like": reach_dataset(6, seed=1, t=12, path="like.hdf5"),
        "noise": reach_dataset(6, seed=2, t=12, noise=0.3, path="noise.hdf5"),
    }
    model = model_profile(
        "cpu",
        text_dim=TEXT_DIM,
        embed_dim=32,
        num_layers=1,
        lowdim_hidden=32,
        dropout=0.0,
        min_std=1e-2,
    )
    optim = OptimConfig(lr=2e-3, warmup_steps=5)
    ref = ReferenceConfig(epochs=40, batch_size=16, workers=1, temperature=2.0)
    result = estimate_weights(
        retrieved, target, model, ref, hash_text_encoder, optim, progress=False
    )
    w = dict(zip(result.modalities, result.weights, strict=True))
    assert w["like"] > 0.9 and w["noise"] < 0.1, w
    like = result.references[0]
    assert sorted(like.epoch_scores) == [24, 28, 32, 36, 40]
    assert like.score == pytest.approx(np.mean(list(like.epoch_scores.values())))
    assert like.n_pairs == 36 and like.n_windows == 72 and like.steps_per_epoch == 5

    out = tmp_path / "weights.json"
    write_weights(result, out)
    doc = json.loads(out.read_text())
    assert set(doc["weights"]) == {"like", "noise"}
    assert doc["per_checkpoint"]["like"].keys() == {"24", "28", "32", "36", "40"}
    assert doc["reduction"] == "mean" and doc["temperature"] == 2.0
    with pytest.raises(UserError, match="already exists"):
        write_weights(result, out)


def test_parallel_reference_training_is_deterministic_and_sum_scales() -> None:
    target = reach_dataset(2, seed=100, t=10)
    retrieved = {"a": reach_dataset(3, seed=1, t=10), "b": reach_dataset(3, seed=2, t=10)}
    model = model_profile("cpu", text_dim=TEXT_DIM, embed_dim=32, num_layers=1, lowdim_hidden=32)
    optim = OptimConfig(lr=2e-3, warmup_steps=2)
    pooled = estimate_weights(
        retrieved,
        target,
        model,
        ReferenceConfig(epochs=5, batch_size=16, workers=2),
        hash_text_encoder,
        optim,
        progress=False,
    )
    serial = estimate_weights(
        retrieved,
        target,
        model,
        ReferenceConfig(epochs=5, batch_size=16, workers=1),
        hash_text_encoder,
        optim,
        progress=False,
    )
    # Each reference training is deterministic given its seed: a worker process equals
    # the same training in-process.
    for a, b in zip(serial.references, pooled.references, strict=True):
        assert a.epoch_scores == b.epoch_scores
    assert serial.weights == pooled.weights
    # "sum" is the per-pair mean times the number of target pairs.
    summed = estimate_weights(
        retrieved,
        target,
        model,
        ReferenceConfig(epochs=5, batch_size=16, workers=1, reduction="sum"),
        hash_text_encoder,
        optim,
        progress=False,
    )
    for s, m in zip(summed.references, serial.references, strict=True):
        np.testing.assert_allclose(s.score, 20 * m.score, rtol=1e-9)


def test_the_target_candidate_is_scored_leave_one_out() -> None:
    from collage.policy.windows import build_store
    from collage.weighting import TARGET, pool_folds, prepare_target_folds, run_reference

    target = reach_dataset(3, seed=100, t=12)
    model = model_profile(
        "cpu",
        obs_keys=("ee_pos",),
        text_dim=TEXT_DIM,
        embed_dim=32,
        num_layers=1,
        lowdim_hidden=32,
        frame_stack=2,
        action_chunk=2,
    )
    ref = ReferenceConfig(epochs=2, batch_size=8)
    folds = prepare_target_folds(target, model, ref, hash_text_encoder)
    whole = build_store([target], model.obs_keys, (), 0, progress=False)
    assert len(folds) == 3
    for i, job in enumerate(folds):
        held_out = whole.actions[whole.ep_start[i] : whole.ep_end[i]]
        np.testing.assert_array_equal(job.target.actions, held_out)  # scored on demo i only
        assert (
            len(job.retrieved.ep_start) == 2
            and job.retrieved.n_frames + len(held_out) == whole.n_frames
        )  # trained on every other demo
        assert not any(
            np.array_equal(job.retrieved.actions[s:e], held_out)
            for s, e in zip(job.retrieved.ep_start, job.retrieved.ep_end, strict=True)
        )
    results = [run_reference(j) for j in folds]
    pooled = pool_folds(results, "mean")
    assert pooled.modality == TARGET and pooled.n_pairs == sum(r.n_pairs for r in results)
    expect = sum(r.score * r.n_pairs for r in results) / pooled.n_pairs
    assert pooled.score == pytest.approx(expect)
    assert pool_folds(results, "sum").score == pytest.approx(sum(r.score for r in results))
    with pytest.raises(UserError, match="at least 2"):
        prepare_target_folds(reach_dataset(1, seed=3, t=12), model, ref, hash_text_encoder)


def test_reference_policies_train_on_the_device_they_are_given(monkeypatch) -> None:
    import torch

    import collage.policy.train as train_mod
    from collage.weighting import prepare_target_folds

    target = reach_dataset(2, seed=100, t=10)
    retrieved = {"a": reach_dataset(3, seed=1, t=10), "b": reach_dataset(3, seed=2, t=10)}
    model = model_profile("cpu", text_dim=TEXT_DIM, embed_dim=32, num_layers=1, lowdim_hidden=32)
    ref = ReferenceConfig(epochs=2, batch_size=16, workers=1)
    base = estimate_weights(retrieved, target, model, ref, hash_text_encoder, progress=False)
    seen: list[str] = []

    class Recording(train_mod.Trainer):
        def __init__(self, *args, device: str = "cpu", **kwargs) -> None:  # type: ignore[no-untyped-def]
            seen.append(device)
            super().__init__(*args, device=device, **kwargs)

    monkeypatch.setattr(train_mod, "Trainer", Recording)
    on_cpu = estimate_weights(
        retrieved, target, model, ref, hash_text_encoder, progress=False, device="cpu"
    )
    assert seen == ["cpu", "cpu"] and on_cpu.weights == base.weights
    assert {
        j.device
        for j in prepare_target_folds(target, model, ref, hash_text_encoder, device="cuda:1")
    } == {"cuda:1"}
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(UserError, match="reference policy: device: 'cuda' but no CUDA device"):
        estimate_weights(
            retrieved, target, model, ref, hash_text_encoder, progress=False, device="cuda"
        )
    assert len(seen) == 2  # refused before any training


@pytest.mark.skipif(not __import__("torch").cuda.is_available(), reason="needs a CUDA device")
def test_on_cuda_reference_scores_agree_with_the_cpu() -> None:
    target = reach_dataset(2, seed=100, t=10)
    retrieved = {"a": reach_dataset(3, seed=1, t=10), "b": reach_dataset(3, seed=2, t=10)}
    model = model_profile(
        "cpu", text_dim=TEXT_DIM, embed_dim=32, num_layers=1, lowdim_hidden=32, dropout=0.0
    )
    ref = ReferenceConfig(epochs=2, batch_size=16, workers=1)
    runs = [
        estimate_weights(retrieved, target, model, ref, hash_text_encoder, progress=False, device=d)
        for d in ("cpu", "cuda")
    ]
    np.testing.assert_allclose(
        [r.score for r in runs[1].references],
        [r.score for r in runs[0].references],
        rtol=1e-2,
        atol=1e-2,
    )


def test_per_dimension_scores_are_the_sum_over_the_action_width() -> None:
    """score_scale "per-dimension": softmax(S / A / T), the sum's softmax at T × A; the
    weights file records the scale and width only then (the paper's stays byte-equal)."""
    from collage.policy.config import ModelConfig, ReferenceConfig
    from collage.weighting import ReferenceResult, combine, softmax_weights

    refs = [ReferenceResult(m, {1: s}, s, 10, 10, 1, 0.0) for m, s in (("a", -7.0), ("b", -21.0))]
    per = combine(refs, ModelConfig(), ReferenceConfig(score_scale="per-dimension"), action_dim=7)
    assert per.weights == pytest.approx(list(softmax_weights([-1.0, -3.0], 2.0)))
    wide = combine(refs, ModelConfig(), ReferenceConfig(temperature=14.0))
    assert per.weights == pytest.approx(wide.weights)
    assert per.to_json()["score_scale"] == "per-dimension" and per.to_json()["action_dim"] == 7
    assert "score_scale" not in combine(refs, ModelConfig(), ReferenceConfig()).to_json()
    with pytest.raises(ValueError, match="action width"):
        combine(refs, ModelConfig(), ReferenceConfig(score_scale="per-dimension"))
