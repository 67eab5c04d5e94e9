"""Frozen visual features: store look-ups for whole datasets and retrieved windows, the
policy and reference policies on them, the checkpoint's encoder record, and live
embedding in rollouts equal to the store's vectors.

Real data: robomimic's Lift test file (84² agentview and eye-in-hand cameras), embedded
by EfficientNet-lite0 at 32² to keep the tests fast.
"""

from __future__ import annotations

import dataclasses
import json
import pickle
from pathlib import Path

import numpy as np
import pytest

from collage.data import open_dataset, write_robomimic
from collage.data.episode import Dataset
from collage.errors import UserError
from collage.features import embed_dataset, get_encoder
from collage.features.store import store_dir
from collage.policy.checkpoint import load_checkpoint
from collage.policy.config import (
    ModelConfig,
    OptimConfig,
    ReferenceConfig,
    TrainConfig,
    TrainDataConfig,
    TrainRunConfig,
    model_profile,
    run_config_from_mapping,
)
from collage.policy.frozen import FrozenFeatures
from collage.policy.rollout import load_policy
from collage.policy.train import train_final
from collage.retrieval.matches import Match
from collage.retrieval.materialize import window_indices, write_retrieved_set
from collage.settings import validate
from collage.weighting import estimate_weights
from policy_synth import TEXT_DIM, hash_text_encoder, reach_dataset

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
LIFT = SHARED / "robomimic_lift" / "test.hdf5"
CAMS = ("agentview", "robot0_eye_in_hand")
OPTIONS = {"image_size": 32}
# Vectors of the same pixels agree to ~1e-6 relative across batch sizes and thread counts
# (float summation order); a one-grey-level change of every pixel already moves them ~3%.
REL_TOL = 1e-4


def rel_err(a: np.ndarray, b: np.ndarray) -> float:
    """Largest per-row relative L2 difference."""
    return float((np.linalg.norm(a - b, axis=1) / np.linalg.norm(b, axis=1)).max())


@pytest.fixture(scope="module")
def lift() -> dict:
    if not LIFT.exists():
        pytest.skip(f"real test data not found at {LIFT}")
    import torch

    torch.set_num_threads(1)
    prior = open_dataset(LIFT)  # keys demo_0..9, provenance key = dataset key
    target = Dataset([prior[0], prior[1]], path="target")
    enc = get_encoder("visual", "efficientnet-lite0", **OPTIONS)
    return {"prior": prior, "target": target, "enc": enc}


def _stores(lift: dict, tmp: Path) -> FrozenFeatures:
    for ds in (lift["prior"], lift["target"]):
        embed_dataset(ds, lift["enc"], tmp, cameras=list(CAMS), progress=False)
    return FrozenFeatures(
        target=str(store_dir(tmp, lift["target"], lift["enc"], list(CAMS))),
        prior=str(store_dir(tmp, lift["prior"], lift["enc"], list(CAMS))),
    )


def _match(key: str, index: int, start: int, end: int, rank: int) -> Match:
    return Match(
        modality="visual",
        target_episode="demo_0",
        seg_start=0,
        seg_end=10,
        prior_dataset="lift",
        episode_key=key,
        episode_index=index,
        start=start,
        end=end,
        cost=0.1 * rank,
        rank=rank,
    )


def _model(options: dict | None = None, **kw: object) -> ModelConfig:
    return model_profile(
        "cpu",
        text_dim=TEXT_DIM,
        embed_dim=32,
        num_layers=1,
        lowdim_hidden=32,
        obs_keys=("ee_pos",),
        visual_features="efficientnet-lite0",
        visual_options=OPTIONS if options is None else options,
        **kw,
    )


@pytest.fixture(scope="module")
def stores(lift: dict, tmp_path_factory: pytest.TempPathFactory) -> dict:
    tmp = tmp_path_factory.mktemp("frozen")
    features = _stores(lift, tmp / "cache")
    prior = lift["prior"]
    t3, t7 = len(prior[3]), len(prior[7])
    # Clamped at the start, in the middle, clamped at the end.
    matches = [
        _match("demo_3", 3, 0, 6, 0),
        _match("demo_5", 5, 20, 30, 1),
        _match("demo_7", 7, t7 - 4, t7, 2),
    ]
    path = write_retrieved_set(tmp / "visual.hdf5", matches, prior, frame_stack=5, action_chunk=5)
    assert t3 > 11
    return {"features": features, "retrieved": open_dataset(path), "matches": matches, "tmp": tmp}


def test_window_vectors_are_the_prior_rows_and_the_encoders_vectors(lift, stores) -> None:
    """A retrieved set read back from HDF5 finds its vectors in the prior's store: the rows
    of its match with the window's edge padding, equal to embedding its own frames."""
    index = stores["features"].open(_model())
    retrieved = stores["retrieved"]
    rows = index.for_dataset(retrieved, "visual.hdf5")
    prior_emb = embed_dataset(
        lift["prior"],
        lift["enc"],
        Path(stores["features"].prior).parent,
        cameras=list(CAMS),
        progress=False,
    )
    for j, (ep, m) in enumerate(zip(retrieved, stores["matches"], strict=True)):
        got = rows(j, ep)
        t = len(lift["prior"][m.episode_index])
        idx = window_indices(m.start, m.end, t, 5, 5)
        assert got.shape == (len(ep), 1280) == (len(idx), 1280)
        np.testing.assert_array_equal(got, prior_emb.episode(m.episode_index)[idx])
        # The window's own pixels (read back from the retrieved file), embedded afresh.
        assert rel_err(got, lift["enc"].encode_episode(ep, list(CAMS))) < REL_TOL
        # A file without the match attrs: the provenance (key, range) finds the same rows.
        bare = dataclasses.replace(
            ep, attrs={k: v for k, v in ep.attrs.items() if not k.startswith("prior_")}
        )
        np.testing.assert_array_equal(rows(j, bare), got)
    assert index.spec().cameras == CAMS and index.spec().frame_size == (84, 84)


def test_windows_of_a_folder_prior_need_the_match_attrs(tmp_path) -> None:
    """In a folder the reader prefixes keys with the file name, so a window's provenance key
    is not the store's key; the attrs materialisation writes name the prior episode."""
    folder = tmp_path / "prior"
    for name, seed in (("a", 1), ("b", 2)):
        write_robomimic(folder / f"{name}.hdf5", reach_dataset(2, seed=seed, t=12, camera=True))
    prior = open_dataset(folder)
    assert prior[2].key == "b/demo_0" and prior[2].provenance.episode_key == "demo_0"
    enc = get_encoder("visual", "efficientnet-lite0", **OPTIONS)
    emb = embed_dataset(prior, enc, tmp_path / "cache", progress=False)
    win = open_dataset(
        write_retrieved_set(
            tmp_path / "r.hdf5",
            [_match("b/demo_0", 2, 3, 7, 0)],
            prior,
            frame_stack=2,
            action_chunk=3,
        )
    )
    features = FrozenFeatures(prior=str(store_dir(tmp_path / "cache", prior, enc)))
    index = features.open(
        model_profile("cpu", visual_features="efficientnet-lite0", visual_options=OPTIONS)
    )
    rows = index.for_dataset(win, "r.hdf5")
    np.testing.assert_array_equal(rows(0, win[0]), emb.episode(2)[window_indices(3, 7, 12, 2, 3)])
    assert index.spec().cameras == ("front",)  # the store read every RGB camera
    bare = dataclasses.replace(
        win[0], attrs={k: v for k, v in win[0].attrs.items() if not k.startswith("prior_")}
    )
    with pytest.raises(UserError, match="does not hold"):
        rows(0, bare)


def test_reference_and_final_policies_train_on_frozen_features(lift, stores) -> None:
    features, retrieved, tmp = stores["features"], stores["retrieved"], stores["tmp"]
    assert pickle.loads(pickle.dumps(features)) == features  # paths only: crosses processes
    model = _model()
    weights = estimate_weights(
        {"visual": retrieved, "again": retrieved},
        lift["target"],
        model,
        ReferenceConfig(epochs=2, batch_size=8, workers=1),
        hash_text_encoder,
        OptimConfig(lr=1e-3, warmup_steps=0),
        progress=False,
        features=features,
    )
    assert np.isfinite([r.score for r in weights.references]).all()
    assert weights.config["features"]["prior"]["encoder_id"] == lift["enc"].id
    with pytest.raises(UserError, match="embedding-store folders"):
        estimate_weights(
            {"visual": retrieved},
            lift["target"],
            model,
            ReferenceConfig(),
            hash_text_encoder,
            progress=False,
        )

    def run(mode: str, out: str) -> TrainRunConfig:
        return TrainRunConfig(
            out=str(tmp / out),
            data=TrainDataConfig(
                mode=mode,
                target="t",
                retrieved=("visual.hdf5",),
                prior="p",
                weight_values=(1.0,) if mode == "weighted" else (),
            ),
            model=model,
            optim=OptimConfig(lr=1e-3, warmup_steps=0),
            train=TrainConfig(steps=3, batch_size=8, log_every=1, checkpoint_every=100),
        )

    kw = {"text_encoder": hash_text_encoder, "progress": False}
    with pytest.raises(UserError, match=r"data\.target_features"):
        train_final(run("weighted", "none"), lift["target"], [retrieved], **kw)
    path = train_final(run("weighted", "c"), lift["target"], [retrieved], features=features, **kw)
    # Multi-task reads the prior whole, found in its store by fingerprint.
    train_final(run("prior", "mt"), lift["target"], prior=lift["prior"], features=features, **kw)

    visual = load_checkpoint(path).policy["visual"]
    assert visual["encoder"] == "efficientnet-lite0" and visual["encoder_id"] == lift["enc"].id
    assert visual["cameras"] == list(CAMS) and visual["frame_size"] == [84, 84]
    assert visual["options"] == {"image_size": 32, "channels_last": True}

    policy = load_policy(path, text_encoder=hash_text_encoder)
    assert policy.cameras == CAMS and policy.render_size == 84
    ep = lift["target"][1]
    store_rows = embed_dataset(
        lift["target"],
        lift["enc"],
        Path(features.target).parent,
        cameras=list(CAMS),
        progress=False,
    ).episode(1)
    history = [
        {"ee_pos": ep.ee_pos[t], **{f"image/{c}": ep.cameras[c].rgb[t] for c in CAMS}}
        for t in range(8)
    ]
    chunk = policy(history[:1], ep.instruction)
    assert chunk.shape == (5, 7) and np.isfinite(chunk).all()
    # The vectors the policy computes from frames equal the store's for those frames.
    assert rel_err(policy.frame_features(history[3:8]), np.asarray(store_rows[3:8])) < REL_TOL
    policy(history[:6], ep.instruction)
    # The pickled policy carries neither the encoder nor cached vectors; a copy acts the same.
    state = policy.__getstate__()
    assert state["_feature_cache"] == {} and all(
        type(v).__module__.split(".")[:2] != ["collage", "features"] for v in state.values()
    )
    clone = pickle.loads(pickle.dumps(policy))
    np.testing.assert_allclose(
        clone(history[:6], ep.instruction),
        policy(history[:6], ep.instruction),
        rtol=1e-5,
        atol=1e-6,
    )
    # Each frame is embedded once while it stays in the window, recognised by content.
    import collage.policy.frozen as frozen

    embedded: list[int] = []
    real = frozen.embed_frames

    def counting(spec, frames, **kw):  # type: ignore[no-untyped-def]
        embedded.append(len(frames[CAMS[0]]))
        return real(spec, frames, **kw)

    frozen.embed_frames = counting
    try:
        policy.reset()
        policy(history[:1], ep.instruction)
        policy(history[:6], ep.instruction)
        reused = [dict(o) for o in history[2:7]]  # same frames, new observation objects
        policy(reused, ep.instruction)
        buffer = dict(history[7])  # an environment writing new frames into one buffer
        policy([*history[3:7], buffer], ep.instruction)
        buffer[f"image/{CAMS[0]}"] = ep.cameras[CAMS[0]].rgb[9]
        last = policy.frame_features([*history[3:7], buffer])
    finally:
        frozen.embed_frames = real
    assert embedded == [1, 5, 1, 1, 1]
    assert (
        rel_err(
            last[-1:],
            real(policy.spec.visual, {c: np.asarray(buffer[f"image/{c}"])[None] for c in CAMS}),
        )
        < REL_TOL
    )
    small = dict(history[0], **{f"image/{CAMS[0]}": ep.cameras[CAMS[0]].rgb[0][:64, :64]})
    with pytest.raises(UserError, match="84×84"):
        policy.frame_features([small])


def test_stores_are_checked_against_the_model_and_the_data(lift, stores, tmp_path) -> None:
    features, retrieved = stores["features"], stores["retrieved"]
    with pytest.raises(UserError, match="encoder options"):
        features.open(_model({"image_size": 64}))
    with pytest.raises(UserError, match="visual_cameras"):
        features.open(_model(visual_cameras=("agentview",)))
    with pytest.raises(UserError, match=r"no meta\.json"):
        FrozenFeatures(prior=str(tmp_path / "nothing")).open(_model())
    # A dataset that was never embedded and is not a retrieved window.
    index = features.open(_model())
    other = Dataset([lift["prior"][4]], path="other")
    with pytest.raises(UserError, match="not a retrieved window"):
        index.for_dataset(other, "other")(0, other[0])
    # Windows need the prior's store.
    only_target = FrozenFeatures(target=features.target).open(_model())
    with pytest.raises(UserError, match=r"features\.prior"):
        only_target.for_dataset(retrieved, "r")(0, retrieved[0])
    # Windows of another prior: the store does not hold their episode.
    foreign = dataclasses.replace(
        retrieved[0], attrs={**retrieved[0].attrs, "prior_episode": "demo_99"}
    )
    with pytest.raises(UserError, match="does not hold"):
        index.for_dataset(retrieved, "r")(0, foreign)


def test_model_config_checks_the_visual_fields() -> None:
    cfg = _model(visual_cameras=("agentview",))
    assert cfg.visual_encoder_config() == {"image_size": 32, "channels_last": True}
    assert hash(cfg) == hash(_model(visual_cameras=("agentview",)))  # a table, hashed by value
    assert ModelConfig(obs_keys=(), visual_features="efficientnet-lite0").visual_features
    for kw, message in (
        ({"visual_features": "resnet"}, "not a visual encoder"),
        ({"visual_features": "minilm"}, "not a visual encoder"),
        (
            {"visual_features": "efficientnet-lite0", "visual_options": {"size": 3}},
            "unknown key 'size'",
        ),
        (
            {"visual_features": "efficientnet-lite0", "visual_options": {"image_size": 8}},
            "image_size: must be >= 32",
        ),
        ({"visual_options": {"image_size": 64}}, r"\[model\].visual_options: set only with"),
        ({"visual_cameras": ["corner"]}, r"\[model\].visual_cameras: set only with"),
        ({"visual_features": "efficientnet-lite0", "visual_cameras": ["a", "a"]}, "distinct"),
    ):
        with pytest.raises(UserError, match=message):
            validate(ModelConfig, kw, "c.toml: [model]")
    run = run_config_from_mapping(
        {
            "profile": "cpu",
            "data": {"mode": "target", "target": "t.hdf5", "target_features": "cache/x"},
            "model": {
                "obs_keys": ["ee_pos"],
                "visual_features": "efficientnet-lite0",
                "visual_options": {"image_size": 128},
                "visual_cameras": ["corner"],
            },
        },
        "run.toml",
    )
    assert run.model.visual_options == {"image_size": 128}
    assert run.data.target_features == "cache/x"
    with pytest.raises(UserError, match="expected a table"):
        run_config_from_mapping(
            {
                "data": {"mode": "target", "target": "t"},
                "model": {
                    "visual_features": "efficientnet-lite0",
                    "visual_options": "image_size=3",
                },
            },
            "run.toml",
        )


def test_cli_embed_weigh_train_with_frozen_features(lift, tmp_path, monkeypatch, capsys) -> None:
    from collage.cli import main
    from collage.policy import text

    monkeypatch.setattr(
        text, "resolve_text_encoder", lambda name: lambda t: np.tile(hash_text_encoder(t), (1, 24))
    )
    monkeypatch.chdir(tmp_path)
    write_robomimic(tmp_path / "target.hdf5", [lift["prior"][0], lift["prior"][1]])
    write_retrieved_set(
        tmp_path / "visual.hdf5",
        [_match("demo_4", 4, 10, 20, 0)],
        lift["prior"],
        frame_stack=5,
        action_chunk=5,
    )
    folders = []
    for path in ("target.hdf5", str(LIFT)):
        assert (
            main(
                [
                    "embed",
                    path,
                    "--modality",
                    "visual",
                    "--set",
                    "image_size=32",
                    "--embed-camera",
                    "agentview",
                    "--cache",
                    "cache",
                    "--quiet",
                ]
            )
            == 0
        )
        folders.append(capsys.readouterr().out.splitlines()[0])
    target_store, prior_store = folders  # relative to the working directory and the config
    cfg = tmp_path / "run.toml"
    cfg.write_text(
        'profile = "cpu"\nout = "run"\n'
        '[model]\nembed_dim = 32\nnum_layers = 1\nobs_keys = ["ee_pos"]\n'
        'visual_features = "efficientnet-lite0"\nvisual_options = {image_size = 32}\n'
        "[reference]\nepochs = 2\nworkers = 1\n"
        '[data]\nmode = "weighted"\ntarget = "target.hdf5"\nretrieved = ["visual.hdf5"]\n'
        f'weights = "weights.json"\ntarget_features = "{target_store}"\n'
        f'prior_features = "{prior_store}"\n'
        "[train]\nsteps = 3\nbatch_size = 4\nlog_every = 1\n"
    )
    weigh = [
        "weigh",
        "--retrieved",
        "visual.hdf5",
        "--target",
        "target.hdf5",
        "--out",
        "weights.json",
        "--config",
        str(cfg),
    ]
    assert main(weigh) == 2  # the reference policies need the store folders
    assert "embedding-store folders" in capsys.readouterr().err
    assert main([*weigh, "--target-features", target_store, "--prior-features", "nowhere"]) == 2
    assert "nowhere: no such folder" in capsys.readouterr().err
    assert not (tmp_path / "weights.json").exists()
    assert main([*weigh, "--target-features", target_store, "--prior-features", prior_store]) == 0
    assert main(["train", "--config", str(cfg)]) == 0
    policy = load_policy(tmp_path / "run")
    assert policy.cameras == ("agentview",) and policy.render_size == 84
    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert saved["features"]["prior"]["encoder_id"] == lift["enc"].id
