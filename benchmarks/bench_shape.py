"""PointNet++ frames/s on the CPU: today's encoder against revision 0, in one process.

Goal (issue 18, item 3): at least 5x revision 0's frames/s at the full benchmark's sizes
(configs/metaworld-ml45.toml: PointNetConfig's defaults, 1024 points, sa1 = 512/0.2/32,
sa2 = 128/0.4/64) on 2 cores, with vectors within 1e-5 (relative) of revision 0's.

Depth frames are rendered from Meta-World (corner camera, 128 x 128, one `door-open`
demo) when MuJoCo renders here, else synthetic depth blobs. Both models share weights
with non-trivial BatchNorm statistics. Each repetition times the reference then the new
path on the same batches (interleaved: a shared machine's load varies); the figures are
the best repetition of each, wall and process CPU time per frame.

    .venv/bin/python benchmarks/bench_shape.py [--threads 2] [--frames 64] [--batch-size 32]
        [--reps 3] [--tier full|cpu]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

TIER_CONFIG = {"full": "configs/metaworld-ml45.toml", "cpu": "configs/metaworld-ml45-cpu.toml"}


def depth_camera(frames: int) -> tuple[object, str]:
    """A camera with depth, mask and intrinsics: rendered if possible, else synthetic."""
    from collage.data.episode import Camera

    try:
        from collage.data import open_dataset
        from collage.envs.metaworld import GenerateConfig, generate_demos, rendering_available

        if rendering_available()[0]:
            out = Path(tempfile.mkdtemp(prefix="bench-shape-"))
            generate_demos(
                GenerateConfig(
                    out=out, tasks=("door-open",), demos=1, image_size=128, seed=3, workers=1
                )
            )
            cam = open_dataset(out)[0].cameras["corner"]
            t = min(frames, len(cam.depth))
            return Camera(
                depth=np.asarray(cam.depth[:t]),
                segmentation=np.asarray(cam.segmentation[:t]),
                intrinsics=cam.intrinsics,
            ), "metaworld door-open, corner 128x128"
    except ImportError:
        pass
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:128, 0:128]
    depth = 1.5 + 0.2 * np.sin(xx / 9.0 + rng.uniform(0, 6, (frames, 1, 1)))
    mask = ((xx - 64) ** 2 + (yy - 70) ** 2 < 1500)[None].repeat(frames, 0)
    k = np.array([[110.0, 0, 64], [0, 110.0, 64], [0, 0, 1]])
    return Camera(
        depth=depth.astype(np.float32), segmentation=mask.astype(np.uint8), intrinsics=k
    ), "synthetic depth blobs 128x128"


def tier_config(tier: str) -> object:
    import tomllib

    from collage.features.shape import PointNetConfig

    with open(Path(__file__).resolve().parents[1] / TIER_CONFIG[tier], "rb") as f:
        opts = tomllib.load(f).get("features", {}).get("shape", {})
    sizes = {k: v for k, v in opts.items() if k in ("num_points", "sa1", "sa2", "embed_dim")}
    return PointNetConfig(**sizes)


def timed(fn: object) -> tuple[float, float]:
    w, c = time.perf_counter(), time.process_time()
    fn()  # type: ignore[operator]
    return time.perf_counter() - w, time.process_time() - c


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--frames", type=int, default=64)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--tier", choices=sorted(TIER_CONFIG), default="full")
    args = ap.parse_args()
    import torch

    from collage.features import shape_reference as ref
    from collage.features.shape import build_pointnet2, camera_clouds

    torch.set_num_threads(args.threads)
    cfg = tier_config(args.tier)
    cam, source = depth_camera(args.frames)
    n = len(cam.depth)  # type: ignore[attr-defined]
    prep_new = timed(lambda: camera_clouds(cam, "c", 0, n, cfg.num_points, False))  # type: ignore[arg-type]
    prep_old = timed(
        lambda: [
            ref.point_cloud(
                cam.depth[i],
                cam.segmentation[i],  # type: ignore[attr-defined]
                cam.intrinsics,
                cfg.num_points,
            )
            for i in range(n)
        ]
    )
    x = torch.from_numpy(camera_clouds(cam, "c", 0, n, cfg.num_points, False))  # type: ignore[arg-type]
    torch.manual_seed(0)
    model = build_pointnet2(cfg).train()
    with torch.no_grad():  # BatchNorm statistics of real clouds, so the folding matters
        model.encode(x[: args.batch_size])
    model.eval()
    batches = [x[i : i + args.batch_size] for i in range(0, n, args.batch_size)]
    old_t, new_t = [], []
    with torch.inference_mode():
        model.encode(batches[0])  # compile the numba kernels outside the timing
        for _ in range(args.reps):
            old_t.append(timed(lambda: [ref.reference_encode(model, b) for b in batches]))
            new_t.append(timed(lambda: [model.encode(b) for b in batches]))
        old_v = torch.cat([ref.reference_encode(model, b) for b in batches])
        new_v = torch.cat([model.encode(b) for b in batches])
    best_old, best_new = min(old_t), min(new_t)
    print(
        json.dumps(
            {
                "frames": n,
                "source": source,
                "tier": args.tier,
                "threads": args.threads,
                "batch_size": args.batch_size,
                "config": {"num_points": cfg.num_points, "sa1": cfg.sa1, "sa2": cfg.sa2},
                "reference_fps": n / best_old[0],
                "new_fps": n / best_new[0],
                "speedup_wall": best_old[0] / best_new[0],
                "speedup_cpu": min(t[1] for t in old_t) / min(t[1] for t in new_t),
                "reference_ms_per_frame": 1e3 * best_old[0] / n,
                "new_ms_per_frame": 1e3 * best_new[0] / n,
                "prepare_ms_per_frame": 1e3 * prep_new[0] / n,
                "prepare_reference_ms_per_frame": 1e3 * prep_old[0] / n,
                "max_rel_diff": float((new_v - old_v).abs().max() / old_v.abs().max()),
                "all_wall_s": {"reference": [t[0] for t in old_t], "new": [t[0] for t in new_t]},
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    main()
