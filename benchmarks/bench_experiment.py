"""Estimate the CPU time of the full benchmark (configs/metaworld-ml45.toml) per stage.

Measures each stage's cost per unit on small real inputs at the full config's settings
(128x128 images, the default encoders, the paper-size policy with a camera) and
multiplies by the unit counts of the full benchmark. Units: generated frames, embedded
frames, encoder training samples × epochs, S-DTW queries × prior frames, training steps,
rollout steps. It is an estimate: per-unit costs are measured once, on this machine, and
demo lengths and segment counts are typical values (printed with the result).

    .venv/bin/python benchmarks/bench_experiment.py [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

os.environ.setdefault("HF_HUB_OFFLINE", "1")

# The full benchmark's sizes (configs/metaworld-ml45.toml) and typical values.
PRIOR_TASKS, PRIOR_DEMOS, TARGET_TASKS, TARGET_DEMOS = 45, 50, 5, 5
METHODS, SEEDS, STEPS, EPISODES, K = 11, 3, 60_000, 50, 100
SEGMENTS_PER_DEMO = 3  # typical velocity segments of a Meta-World demo
MEAN_ROLLOUT_STEPS = 300  # successes stop early, failures run to max_steps = 500
REF_EPOCHS = 100


def _timed(fn: Any) -> tuple[float, Any]:
    t0 = time.process_time()
    out = fn()
    return time.process_time() - t0, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", help="also write the figures here")
    args = ap.parse_args()

    from collage.data import open_dataset
    from collage.envs.metaworld import GenerateConfig, generate_demos
    from collage.features import embed_dataset, get_encoder

    tmp = Path(tempfile.mkdtemp(prefix="bench-exp-"))
    per: dict[str, float] = {}

    # Generation: 2 demos at 128x128 with RGB, depth and masks, in this process.
    cpu, _ = _timed(
        lambda: generate_demos(
            GenerateConfig(
                out=tmp / "data", tasks=("door-open",), demos=2, image_size=128, workers=0
            )
        )
    )
    ds = open_dataset(tmp / "data" / "door-open.hdf5")
    frames = int(ds.lengths().sum())
    mean_len = frames / len(ds)
    per["data s/frame"] = cpu / frames

    # Embedding (and, for trained encoders, fitting) per frame.
    fit_units = {
        "flow-ae": (10, 4096),
        "pointnet2": (10, 4096),
        "br-vae": (20, 100_000),
        "fr-vae": (10, 4096),
    }
    embed_cost: dict[str, float] = {}
    fit_cost: dict[str, float] = {}
    for modality, name in (
        ("visual", None),
        ("motion", "flow-ae"),
        ("shape", "pointnet2"),
        ("language", None),
        ("state", "br-vae"),
        ("motion", "fr-vae"),
    ):
        enc = get_encoder(modality, name)
        if enc.trainable:
            cpu, _ = _timed(lambda enc=enc: enc.fit(ds, epochs=1, progress=False))
            samples = min(frames, int(enc.config.max_train_frames))
            fit_cost[enc.name] = cpu / samples
        cpu, _ = _timed(lambda enc=enc: embed_dataset(ds, enc, tmp / "emb", progress=False))
        embed_cost[enc.name] = cpu / (len(ds) if enc.per_episode else frames)

    # S-DTW: queries of ~50 frames against a random prior, cost per query per prior frame.
    from collage.retrieval import search

    rng = np.random.default_rng(0)
    n_prior, dim = 40_000, 1280
    prior = rng.standard_normal((n_prior, dim), dtype=np.float32)
    offsets = np.arange(0, n_prior + 1, 100, dtype=np.int64)
    queries = [rng.standard_normal((50, dim), dtype=np.float32) for _ in range(4)]
    search(queries[:1], prior[:1000], offsets[:11], 5)  # compile the kernels first
    cpu, _ = _timed(lambda: search(queries, prior, offsets, 25))
    sdtw = cpu / len(queries) / n_prior

    # Policy training (paper size, corner camera 128x128 + ee_pos + gripper) and rollouts.
    from collage.envs.metaworld import evaluate
    from collage.policy.config import (
        OptimConfig,
        TrainConfig,
        TrainDataConfig,
        TrainRunConfig,
        model_profile,
    )
    from collage.policy.rollout import load_policy
    from collage.policy.train import train_final

    model = model_profile("paper", obs_keys=("ee_pos", "gripper"), cameras=("corner",))

    def train(steps: int, out: str) -> Path:
        run = TrainRunConfig(
            out=str(tmp / out),
            profile="paper",
            data=TrainDataConfig(mode="target", target="t"),
            model=model,
            optim=OptimConfig(),
            train=TrainConfig(steps=steps, batch_size=32),
        )
        return train_final(run, ds, progress=False)

    c2, _ = _timed(lambda: train(2, "t2"))
    c6, ckpt = _timed(lambda: train(6, "t6"))
    step = (c6 - c2) / 4
    policy = load_policy(ckpt)
    cpu, res = _timed(
        lambda: evaluate(policy, "door-open", episodes=1, max_steps=100, workers=0, image_size=128)
    )
    rollout_step = cpu / max(1, sum(e.steps for e in res.episodes))

    prior_frames = PRIOR_TASKS * PRIOR_DEMOS * mean_len
    target_frames = TARGET_TASKS * TARGET_DEMOS * mean_len
    queries_n = TARGET_TASKS * TARGET_DEMOS * SEGMENTS_PER_DEMO
    window = mean_len / SEGMENTS_PER_DEMO + 10  # a match plus frame_stack/action_chunk padding
    ref_steps = TARGET_TASKS * 4 * REF_EPOCHS * (K * window / 32)
    policies = METHODS * TARGET_TASKS * SEEDS
    est = {
        "data": (prior_frames + target_frames) * per["data s/frame"],
        "fit": sum(e * min(n, prior_frames) * fit_cost[k] for k, (e, n) in fit_units.items()),
        "embed": sum(
            (prior_frames + target_frames) * c for k, c in embed_cost.items() if k != "minilm"
        ),
        "retrieve": queries_n * 5 * prior_frames * sdtw,  # visual, motion, shape, k400 (x4/2)
        "weigh": ref_steps * step,
        "train": policies * STEPS * step,
        "evaluate": policies * EPISODES * MEAN_ROLLOUT_STEPS * rollout_step,
    }
    out = {
        "measured": {
            "mean_demo_length": mean_len,
            "data_s_per_frame": per["data s/frame"],
            "embed_s_per_frame": embed_cost,
            "fit_s_per_sample_epoch": fit_cost,
            "sdtw_s_per_query_per_prior_frame": sdtw,
            "paper_policy_s_per_step": step,
            "rollout_s_per_step": rollout_step,
        },
        "estimate_cpu_hours": {k: v / 3600 for k, v in est.items()},
        "total_cpu_hours": sum(est.values()) / 3600,
    }
    print(json.dumps(out, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
