"""Training speed of the transformer-GMM policy: optimizer steps per second.

Synthetic Meta-World-shaped data (state 39-d, actions 4-d, 20 episodes × 80 steps, one
RGB camera, one 1280-d frozen visual vector per frame: EfficientNet-lite0's width) through
the real training step (window gather, forward, NLL + l2, backward, Adam). Profiles: "cpu"
and "paper" (embed 256, 4 heads, 8 layers); inputs: low-dim only ("lowdim"), low-dim +
frozen visual features ("frozen", model.visual_features), low-dim + the end-to-end ResNet
on one camera ("rgb"). Run: `.venv/bin/python benchmarks/bench_train.py [--steps N]
[--threads T] [--image-size 84] [--device cuda] [--inputs lowdim,frozen,rgb] [--floor]
[--model embed_dim=64 ...]`; `--floor` also times the model's forward and backward on one
fixed batch; `--model` overrides the profile's [policy.model] values.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from collage.data.episode import Camera, Dataset, Episode
from collage.policy.config import OptimConfig, model_profile
from collage.policy.frozen import VisualSpec
from collage.policy.sampler import MixtureSampler
from collage.policy.train import Trainer, make_source, make_spec
from collage.policy.windows import build_store


def synthetic(n_eps: int, t: int, image_size: int) -> Dataset:
    rng = np.random.default_rng(0)
    eps = []
    for i in range(n_eps):
        eps.append(
            Episode(
                key=f"demo_{i}",
                instruction=f"task {i % 5}",
                actions=rng.uniform(-1, 1, (t, 4)).astype(np.float32),
                ee_pos=rng.normal(size=(t, 3)).astype(np.float32),
                low_dim={"state": rng.normal(size=(t, 39)).astype(np.float32)},
                cameras={
                    "corner": Camera(
                        rgb=rng.integers(0, 255, (t, image_size, image_size, 3), dtype=np.uint8)
                    )
                },
            )
        )
    return Dataset(eps)


FEATURE_DIM = 1280  # EfficientNet-lite0's vector


def bench(
    profile: str,
    inputs: str,
    ds: Dataset,
    steps: int,
    warmup: int,
    device: str,
    batch: int,
    image_size: int,
    floor: bool = False,
    model: dict | None = None,
) -> tuple[float, int]:  # type: ignore[type-arg]
    camera, frozen = inputs == "rgb", inputs == "frozen"
    cfg = model_profile(
        profile,
        cameras=("corner",) if camera else (),
        visual_features="efficientnet-lite0" if frozen else "",
        **(model or {}),
    )
    store = build_store([ds], cfg.obs_keys, cfg.cameras, cfg.image_size, progress=False)
    visual = None
    if frozen:  # what the embedding store would give: one vector per frame
        rng = np.random.default_rng(2)
        store.features = np.abs(rng.normal(size=(store.n_frames, FEATURE_DIM))).astype(np.float32)
        visual = VisualSpec(
            "efficientnet-lite0", {}, "bench", ("corner",), (image_size, image_size), FEATURE_DIM
        )
    emb = np.random.default_rng(1).normal(size=(len(store.instructions), 384)).astype(np.float32)
    spec = make_spec(cfg, store, emb, "", visual=visual)
    source = make_source(store, spec.norm, emb, cfg)
    sampler = MixtureSampler([store.frames_of_sources([0])], [1.0], seed=0)
    trainer = Trainer(spec, source, sampler, OptimConfig(), warmup + steps, batch, 0, device)
    params = sum(p.numel() for p in trainer.model.parameters())
    for _ in range(warmup):
        trainer.step()
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(steps):
        trainer.step()
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    rate = steps / (time.perf_counter() - t0)
    if floor:
        print_floor(trainer, steps, rate)
    return rate, params


def print_floor(trainer: Trainer, steps: int, full: float) -> None:
    """Where a step's time goes: the same model on one fixed batch (no sampling or
    gathering), forward + backward alone and with Adam, against the full step."""
    from collage.policy.model import l2_penalty
    from collage.policy.train import to_torch

    model, opt = trainer.model, trainer.optimizer
    batch = to_torch(
        trainer.source.gather(trainer.sampler.sample(trainer.batch_size)), trainer.device
    )
    t0 = time.perf_counter()
    for _ in range(steps):
        trainer.source.gather(trainer.sampler.sample(trainer.batch_size))
    gather = steps / (time.perf_counter() - t0)

    def timed(update: bool) -> float:
        t0 = time.perf_counter()
        for _ in range(steps):
            low, imgs, text, acts, feats = batch
            loss = -model.log_prob(low, imgs, text, acts, feats).sum(-1).mean()
            loss = loss + trainer.optim_cfg.l2 * l2_penalty(model)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if update:
                torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
                opt.step()
        return steps / (time.perf_counter() - t0)

    fb, fba = timed(False), timed(True)
    print(
        f"      floor: fwd+bwd on a fixed batch {fb:8.2f}/s, + clip + Adam {fba:8.2f}/s, "
        f"batch sampling + gather alone {gather:8.1f}/s; full step {full:.2f}/s = "
        f"{full / fba:.2f} of the fixed-batch step",
        flush=True,
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    ap.add_argument("--image-size", type=int, default=64)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--device", default="cpu")
    ap.add_argument(
        "--floor",
        action="store_true",
        help="also time forward + backward on one fixed batch (the model's floor)",
    )
    ap.add_argument("--only", choices=["cpu", "paper"], default=None)
    ap.add_argument(
        "--inputs", default="lowdim,frozen,rgb", help="comma-separated: lowdim, frozen, rgb"
    )
    ap.add_argument(
        "--model",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a [policy.model] value over the profile's (e.g. embed_dim=64)",
    )
    args = ap.parse_args()
    import json

    model = {k: json.loads(v) for k, v in (m.split("=", 1) for m in args.model)}
    kinds = [k.strip() for k in args.inputs.split(",") if k.strip()]
    if any(k not in ("lowdim", "frozen", "rgb") for k in kinds):
        ap.error(f"--inputs: unknown input in {kinds}")
    if args.threads:
        torch.set_num_threads(args.threads)
    ds = synthetic(20, 80, args.image_size)
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads, device {args.device}, "
        f"batch {args.batch_size}, frame_stack 5, chunk 5, image {args.image_size}²"
    )
    for profile in ("cpu", "paper"):
        if args.only and profile != args.only:
            continue
        for kind in kinds:
            # Image models are much slower on CPU: fewer timed steps keep the run short.
            n = args.steps if kind != "rgb" or args.device != "cpu" else max(3, args.steps // 4)
            rate, params = bench(
                profile,
                kind,
                ds,
                n,
                args.warmup,
                args.device,
                args.batch_size,
                args.image_size,
                args.floor,
                model,
            )
            what = {
                "lowdim": "low-dim",
                "frozen": f"low-dim + frozen {FEATURE_DIM}-d",
                "rgb": f"low-dim + RGB {args.image_size}²",
            }[kind]
            print(
                f"{profile:>5} {what:<22} {params / 1e6:6.2f} M params  "
                f"{rate:8.2f} steps/s  ({n} steps)",
                flush=True,
            )


if __name__ == "__main__":
    main()
