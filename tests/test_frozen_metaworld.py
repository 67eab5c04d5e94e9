"""Frozen visual features in the Meta-World harness: the vectors a policy computes from the
frames the simulator renders equal the embedding store's vectors of the demo's frames.

One scripted demo of `reach` at 64² is generated, embedded through the store and used to
train a tiny policy; the demo's start state (same seed) is then replayed with its own
actions through the harness's episode loop, recording what the policy receives.
"""

from __future__ import annotations

import importlib.util
import os
from typing import ClassVar

import numpy as np
import pytest

from collage.errors import UserError

if importlib.util.find_spec("metaworld") is None:
    pytest.skip("metaworld not installed (pip install -e '.[sim]')", allow_module_level=True)

from collage.envs.metaworld import GenerateConfig, evaluate, generate_demos, gl, rendering_available

RENDER_OK, RENDER_REASON = rendering_available()
if not RENDER_OK:
    os.environ["MUJOCO_GL"] = gl.NO_RENDER
BACKEND = gl.configure_process(render=RENDER_OK)
SIZE = 64
STEPS = 30
# Same pixels give vectors equal to ~1e-6 relative (float summation order differs with
# batch size and threads); a flip, a swapped colour order or a frame rendered at 128² and
# shrunk to 64² moves them by 10-80%, a one-grey-level change of every pixel by ~3%.
REL_TOL = 1e-4


def rel_err(a: np.ndarray, b: np.ndarray) -> float:
    return float((np.linalg.norm(a - b, axis=1) / np.linalg.norm(b, axis=1)).max())


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> dict:
    if not RENDER_OK:
        pytest.skip(f"no headless OpenGL here: {RENDER_REASON}")
    if BACKEND not in gl.RENDER_BACKENDS:
        pytest.skip(f"this test process runs MuJoCo with MUJOCO_GL={BACKEND}")
    import torch

    from collage.data import open_dataset
    from collage.features import embed_dataset, get_encoder
    from collage.features.store import store_dir
    from collage.policy.config import (
        OptimConfig,
        TrainConfig,
        TrainDataConfig,
        TrainRunConfig,
        model_profile,
    )
    from collage.policy.frozen import FrozenFeatures
    from collage.policy.train import train_final
    from policy_synth import hash_text_encoder

    torch.set_num_threads(1)
    tmp = tmp_path_factory.mktemp("frozen-mw")
    generate_demos(
        GenerateConfig(
            out=tmp / "demos", tasks=("reach",), demos=1, image_size=SIZE, seed=3, workers=0
        )
    )
    ds = open_dataset(tmp / "demos" / "reach.hdf5")
    enc = get_encoder("visual", "efficientnet-lite0")  # 128² inputs: the 64² frames upscaled
    emb = embed_dataset(ds, enc, tmp / "cache", cameras=["corner"], progress=False)
    features = FrozenFeatures(target=str(store_dir(tmp / "cache", ds, enc, ["corner"])))
    model = model_profile(
        "cpu",
        text_dim=16,
        embed_dim=32,
        num_layers=1,
        lowdim_hidden=32,
        obs_keys=("ee_pos", "gripper"),
        visual_features="efficientnet-lite0",
    )
    run = TrainRunConfig(
        out=str(tmp / "policy"),
        data=TrainDataConfig(mode="target", target="reach"),
        model=model,
        optim=OptimConfig(warmup_steps=0),
        train=TrainConfig(steps=2, batch_size=4, checkpoint_every=100),
    )
    path = train_final(run, ds, features=features, text_encoder=hash_text_encoder, progress=False)
    return {"ds": ds, "vectors": np.asarray(emb.episode(0)), "path": path}


def test_live_vectors_in_the_simulator_equal_the_stores(trained: dict) -> None:
    from collage.envs.metaworld.evaluate import _EvalJob, run_episodes
    from collage.envs.metaworld.workers import WorkerCache
    from collage.policy.frozen import embed_frames
    from collage.policy.rollout import CheckpointPolicy, load_policy

    loaded = load_policy(trained["path"])
    assert loaded.cameras == ("corner",) and loaded.render_size == SIZE

    class Recording(CheckpointPolicy):
        """The policy, recording the vectors its forward pass receives for each frame."""

        seen: ClassVar[list[tuple[np.ndarray, np.ndarray]]] = []

        def frame_features(self, window):  # type: ignore[no-untyped-def]
            out = super().frame_features(window)
            self.seen.append((window[-1]["image/corner"], out[-1]))
            return out

    ep = trained["ds"][0]
    actions = np.asarray(ep.actions)

    class Replay:
        """Runs the policy on every step, then plays the demo's own action."""

        cameras = loaded.cameras

        def __init__(self) -> None:
            self.policy = Recording(loaded.spec, loaded._state)
            self.t = 0

        def reset(self) -> None:
            self.policy.reset()
            self.t = 0

        def __call__(self, history, instruction):  # type: ignore[no-untyped-def]
            self.policy(history, instruction)
            self.t += 1
            return actions[self.t - 1]

    replay = Replay()
    job = _EvalJob(
        task="reach",
        policy=replay,
        episodes=(0,),
        seeds=(int(ep.attrs["seed"]),),
        max_steps=STEPS,
        image_size=SIZE,
        video_episode=-1,
        video_camera="corner",
        video_size=SIZE,
    )
    cache = WorkerCache(BACKEND)
    try:
        run_episodes(job, cache)
        frames = np.stack([f for f, _ in Recording.seen])
        live = np.stack([v for _, v in Recording.seen])
        n = len(live)
        assert n >= 10
        # The harness renders the demo's frames exactly (same seed, same actions) ...
        np.testing.assert_array_equal(frames, np.asarray(ep.cameras["corner"].rgb[:n]))
        # ... and the policy's vectors of them are the store's.
        assert rel_err(live, trained["vectors"][:n]) < REL_TOL

        # The tolerance is tight enough to catch an upside-down or mirrored frame, a
        # swapped colour order, or a frame rendered at another size and resized.
        spec = loaded.spec.visual
        last = frames[-1:]
        want = live[-1:]
        for wrong in (last[:, ::-1], last[:, :, ::-1], last[..., ::-1]):
            got = embed_frames(spec, {"corner": np.ascontiguousarray(wrong)})
            assert rel_err(got, want) > 100 * REL_TOL
        import cv2

        big = cache.rig("reach", "corner", 2 * SIZE, depth=False, mask=False).rgb()
        small = cv2.resize(big, (SIZE, SIZE), interpolation=cv2.INTER_AREA)[None]
        native = cache.rig("reach", "corner", SIZE, depth=False, mask=False).rgb()[None]
        assert (
            rel_err(embed_frames(spec, {"corner": small}), embed_frames(spec, {"corner": native}))
            > 100 * REL_TOL
        )
    finally:
        cache.close()


def test_evaluate_renders_what_the_policy_was_trained_on(trained: dict) -> None:
    from collage.policy.rollout import load_policy

    policy = load_policy(trained["path"])
    # A worker process rebuilds the encoder from the checkpoint's record.
    res = evaluate(policy, "reach", episodes=1, workers=1, max_steps=6)
    assert len(res.episodes) == 1 and res.episodes[0].steps >= 1
    with pytest.raises(UserError, match="64×64"):
        evaluate(policy, "reach", episodes=1, workers=0, max_steps=6, image_size=128)
