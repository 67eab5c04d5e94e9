"""Rollout speed of a policy on frozen visual features in Meta-World: render + embed + policy.

    .venv/bin/python benchmarks/bench_rollout.py [--sizes 64 128] [--episodes 2]
        [--max-steps 200] [--workers 1 2] [--encoder-sizes 128 64] [--task door-lock]
        [--json out.json]

A `cpu`-profile policy (ee_pos + gripper + EfficientNet-lite0 vectors, untrained weights:
speed does not depend on them, and an untrained policy never succeeds early, so every
episode runs `max_steps`) is rolled out through `evaluate`, which renders the policy's
camera at the demos' size every step; the policy embeds the new frames of its window once
per action chunk (5 frames in one batch; EfficientNet at its input size, default 128², so
64² frames are upscaled as the store does) and runs its transformer on the window.

1. Per step, in this process (one torch thread): simulator step, RGB render, embedding
   (one frame alone, and per frame in a batch of 5 as rollouts do), one policy forward
   (once per chunk of 5 steps).
2. End to end: simulator steps per second of `evaluate` with W worker processes (one torch
   thread each, as the harness sets); "steady" leaves out the start-up (spawning workers,
   importing torch, building env, renderer and encoder: timed by a 1-step evaluate). The
   same for the low-dim policy without rendering, for comparison.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def make_policy(
    size: int,
    visual: bool,
    seed: int = 0,  # type: ignore[no-untyped-def]
    encoder_size: int = 128,
):
    import torch

    from collage.envs.metaworld.tasks import INSTRUCTIONS
    from collage.features import get_encoder
    from collage.policy.config import model_profile
    from collage.policy.frozen import VisualSpec
    from collage.policy.rollout import CheckpointPolicy
    from collage.policy.train import PolicySpec
    from collage.policy.windows import Normalizer

    cfg = model_profile(
        "cpu",
        obs_keys=("ee_pos", "gripper"),
        visual_features="efficientnet-lite0" if visual else "",
        visual_options={"image_size": encoder_size} if visual else {},
    )
    spec_visual = None
    feat_mean = None
    if visual:
        enc = get_encoder("visual", "efficientnet-lite0", image_size=encoder_size)
        spec_visual = VisualSpec(
            "efficientnet-lite0",
            cfg.visual_encoder_config(),
            enc.id,
            ("corner",),
            (size, size),
            enc.dim,
        )
        feat_mean = np.zeros(enc.dim, np.float32)
    rng = np.random.default_rng(seed)
    norm = Normalizer(
        np.zeros(4, np.float32),
        np.ones(4, np.float32),
        -np.ones(4, np.float32),
        np.ones(4, np.float32),
        feat_mean,
        1.0,
    )
    instructions = {t: rng.normal(size=384).tolist() for t in INSTRUCTIONS.values()}
    spec = PolicySpec(cfg, 4, 4, norm, "", instructions, spec_visual)
    torch.manual_seed(seed)
    return CheckpointPolicy(spec, spec.build_model().state_dict())


def end_to_end(
    task: str,
    size: int,
    visual: bool,
    episodes: int,
    max_steps: int,
    workers: int,
    encoder_size: int = 128,
) -> dict[str, float]:
    from collage.envs.metaworld import evaluate

    policy = make_policy(size, visual, encoder_size=encoder_size)

    def run(n: int, steps: int) -> tuple[float, int]:
        t0 = time.perf_counter()
        res = evaluate(
            policy,
            task,
            episodes=n,
            workers=workers,
            max_steps=steps,
            image_size=size if visual else None,
            seed=1,
        )
        return time.perf_counter() - t0, sum(r.steps for r in res.episodes)

    startup, _ = run(workers, 1)  # every worker starts and takes one step
    wall, steps = run(episodes, max_steps)
    return {
        "steps": steps,
        "seconds": round(wall, 2),
        "startup_s": round(startup, 2),
        "steps_per_s": round(steps / wall, 2),
        "steady_steps_per_s": round(steps / max(wall - startup, 1e-9), 2),
    }


def per_step(task: str, size: int, reps: int, encoder_size: int = 128) -> dict[str, float]:
    import torch

    from collage.envs.metaworld import gl
    from collage.envs.metaworld.evaluate import observation
    from collage.envs.metaworld.tasks import INSTRUCTIONS
    from collage.envs.metaworld.workers import WorkerCache
    from collage.policy.frozen import embed_frames

    torch.set_num_threads(1)
    cache = WorkerCache(gl.configure_process(render=True))
    try:
        sim = cache.sim(task)
        rig = cache.rig(task, "corner", size, depth=False, mask=False)
        policy = make_policy(size, True, encoder_size=encoder_size)
        sim.reset(5, 500)
        rng = np.random.default_rng(0)

        def timed(fn) -> float:  # type: ignore[no-untyped-def]
            fn()  # warm-up
            t0 = time.perf_counter()
            for _ in range(reps):
                fn()
            return (time.perf_counter() - t0) / reps * 1e3

        out = {"sim_step_ms": timed(lambda: sim.step(rng.uniform(-1, 1, 4)))}
        out["render_ms"] = timed(rig.rgb)
        frame = rig.rgb()[None]
        out["embed_1_ms"] = timed(lambda: embed_frames(policy.spec.visual, {"corner": frame}))
        five = np.repeat(frame, 5, axis=0)
        out["embed_per_frame_of_5_ms"] = (
            timed(lambda: embed_frames(policy.spec.visual, {"corner": five})) / 5
        )
        hist = [
            observation(sim.step(rng.uniform(-1, 1, 4))[0], {"corner": rig.rgb()}) for _ in range(5)
        ]
        instr = INSTRUCTIONS[task]
        policy(hist, instr)  # embeds the five frames once; later calls reuse them
        out["policy_forward_ms"] = timed(lambda: policy(hist, instr))
        return {k: round(v, 2) for k, v in out.items()}
    finally:
        cache.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="door-lock")
    ap.add_argument("--sizes", type=int, nargs="+", default=[64, 128])
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--max-steps", type=int, default=200)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument(
        "--encoder-sizes",
        type=int,
        nargs="+",
        default=[128],
        help="EfficientNet input sizes (model.visual_options.image_size)",
    )
    ap.add_argument("--reps", type=int, default=30, help="repetitions per per-step timing")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    results: dict[str, object] = {}
    for size in args.sizes:
        for enc in args.encoder_sizes:
            parts = per_step(args.task, size, args.reps, enc)
            results[f"per_step_{size}_enc{enc}"] = parts
            print(f"{size}² frames, encoder {enc}², per step (1 thread): {parts}", flush=True)
    for w in args.workers:
        low = end_to_end(args.task, args.sizes[0], False, args.episodes * w, args.max_steps, w)
        results[f"lowdim_w{w}"] = low
        print(f"low-dim, no render, {w} worker(s): {low}", flush=True)
        for size in args.sizes:
            for enc in args.encoder_sizes:
                r = end_to_end(args.task, size, True, args.episodes * w, args.max_steps, w, enc)
                results[f"frozen_{size}_enc{enc}_w{w}"] = r
                print(
                    f"frozen features, {size}² frames, encoder {enc}², render + embed + "
                    f"policy, {w} worker(s): {r}",
                    flush=True,
                )
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
