"""Embedding store speed and memory (a script, not a test).

1. Throughput: the bare model's forward pass on ready tensors vs the store's whole loop
   (JPEG decode + resize + normalise in the prefetch thread, forward, shard commits) at
   the same batch size. Goal: the store reaches >= 90% of the bare forward rate.
2. Memory: peak RSS during `embed_dataset` in a fresh process at two dataset sizes
   (512 and 16384 frames: holding the vectors alone would add 80 MiB). Goal: it does
   not grow with the dataset's size.

Frames decode from a fixed pool of JPEGs (constant memory whatever the dataset size), so
RSS measures the store, not the test data.

    .venv/bin/python benchmarks/bench_embed.py [--frames 1024] [--batch-size 64] [--reps 2] \
        [--device cuda]

`--device` runs part 1 on that torch device (the bare rate then includes the pinned
host-to-device copy and the copy back, as the store's loop does); part 2 stays on the CPU.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time

import numpy as np

from collage.data.episode import Camera, Dataset, Episode, LazyArray


def jpeg_pool(n: int = 16, side: int = 160) -> list[bytes]:
    import cv2

    rng = np.random.default_rng(0)
    _, xx = np.mgrid[0:side, 0:side]
    pool = []
    for k in range(n):
        img = np.zeros((side, side, 3), np.uint8)
        img[:] = rng.integers(40, 200, 3)
        for _ in range(6):
            y, x, h, w = rng.integers(0, side, 4) // [1, 1, 3, 3]
            img[y : y + h + 4, x : x + w + 4] = rng.integers(0, 255, 3)
        img = (img + 10 * np.sin((xx + k) / 5.0)[..., None]).clip(0, 255).astype(np.uint8)
        pool.append(cv2.imencode(".jpg", img)[1].tobytes())
    return pool


def synthetic_dataset(n_frames: int, episode_len: int = 128, side: int = 160) -> Dataset:
    import cv2

    pool = jpeg_pool(side=side)

    def episode(e: int, t: int) -> Episode:
        def load(index: object) -> np.ndarray:
            idx = np.arange(t)[index]  # type: ignore[index]
            return np.stack(
                [
                    cv2.cvtColor(
                        cv2.imdecode(
                            np.frombuffer(pool[(e * 7 + i) % len(pool)], np.uint8), cv2.IMREAD_COLOR
                        ),
                        cv2.COLOR_BGR2RGB,
                    )
                    for i in np.atleast_1d(idx)
                ]
            ).reshape(*np.shape(idx), side, side, 3)

        rgb = LazyArray((t, side, side, 3), np.uint8, load)
        return Episode(
            key=f"ep{e}",
            instruction="bench",
            actions=np.zeros((t, 7), np.float32),
            ee_pos=np.zeros((t, 3), np.float32),
            cameras={"agentview": Camera(rgb)},
        )

    lengths = [episode_len] * (n_frames // episode_len)
    if n_frames % episode_len:
        lengths.append(n_frames % episode_len)

    class Lazy:  # episodes built on access, as the readers do
        def __len__(self) -> int:
            return len(lengths)

        def __getitem__(self, i: int) -> Episode:
            return episode(i, lengths[i])

    return Dataset(Lazy(), path=f"synthetic-{n_frames}")  # type: ignore[arg-type]


def bare_forward(encoder: object, batch_size: int, image_size: int, seconds: float) -> float:
    x = np.random.default_rng(0).normal(size=(batch_size, 3, image_size, image_size))
    x = x.astype(np.float32)
    encoder.forward(x)  # type: ignore[attr-defined]  # warm-up
    n, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        encoder.forward(x)  # type: ignore[attr-defined]
        n += batch_size
    return n / (time.perf_counter() - start)


def throughput(
    frames: int, batch_size: int, image_size: int, reps: int, device: str = "cpu"
) -> dict[str, float]:
    """Best of `reps` alternations of bare forward and store loop (a shared machine's
    load varies; the best of each is the least disturbed)."""
    from collage.features import embed_dataset, get_encoder

    enc = get_encoder("visual", image_size=image_size, device=device)
    ds = synthetic_dataset(frames)
    # One-time costs (content fingerprint, weights hash for the id) are not the loop's.
    ds.fingerprint  # noqa: B018
    enc.id  # noqa: B018
    bare, store = [], []
    for _ in range(reps):
        bare.append(bare_forward(enc, batch_size, image_size, 6.0))
        with tempfile.TemporaryDirectory() as cache:
            start = time.perf_counter()
            embed_dataset(ds, enc, cache, batch_size=batch_size, progress=False)
            store.append(frames / (time.perf_counter() - start))
    return {
        "bare": max(bare),
        "store": max(store),
        "ratio": max(store) / max(bare),
        "bare_all": bare,
        "store_all": store,
    }  # type: ignore[dict-item]


def _rss_mib() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize() / 2**20


def peak_rss_child(frames: int, batch_size: int, image_size: int) -> None:
    """Peak resident memory while `embed_dataset` runs, sampled every 10 ms (the process's
    own high-water mark would be set by model loading, before the loop starts)."""
    import threading

    from collage.features import embed_dataset, get_encoder

    enc = get_encoder("visual", image_size=image_size)
    ds = synthetic_dataset(frames)
    peak = [0.0]
    stop = threading.Event()

    def sample() -> None:
        while not stop.is_set():
            peak[0] = max(peak[0], _rss_mib())
            time.sleep(0.01)

    with tempfile.TemporaryDirectory() as cache:
        base = _rss_mib()
        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        # Small shards so both sizes write several: memory must not grow with their count.
        emb = embed_dataset(ds, enc, cache, batch_size=batch_size, progress=False, shard_rows=256)
        stop.set()
        sampler.join()
        assert emb.vectors.shape == (frames, 1280)
    print(json.dumps({"frames": frames, "rss_before_mib": base, "peak_rss_mib": peak[0]}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1024)
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--image-size", type=int, default=128)
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--device", default="cpu", help="torch device of the throughput part")
    ap.add_argument(
        "--rss-image-size",
        type=int,
        default=32,
        help="smaller images keep the memory runs short; RSS barely depends on it",
    )
    ap.add_argument("--rss-sizes", default="512,16384")
    ap.add_argument("--memory-only", action="store_true", help="skip the throughput part")
    ap.add_argument("--child", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        peak_rss_child(args.child, args.batch_size, args.image_size)
        return
    import torch

    print(
        f"torch threads: {torch.get_num_threads()}, efficientnet-lite0 at "
        f"{args.image_size}², batch {args.batch_size}, device {args.device}"
    )
    if not args.memory_only:
        t = throughput(args.frames, args.batch_size, args.image_size, args.reps, args.device)
        print("bare forward img/s: " + ", ".join(f"{v:.1f}" for v in t["bare_all"]))
        print("store loop   img/s: " + ", ".join(f"{v:.1f}" for v in t["store_all"]))
        print(
            f"best: bare {t['bare']:.1f}, store {t['store']:.1f} img/s = "
            f"{100 * t['ratio']:.0f}% of bare (goal >= 90%)"
        )
    for n in (int(s) for s in args.rss_sizes.split(",")):
        out = subprocess.run(
            [
                sys.executable,
                __file__,
                "--child",
                str(n),
                "--batch-size",
                str(args.batch_size),
                "--image-size",
                str(args.rss_image_size),
            ],
            check=True,
            capture_output=True,
            text=True,
        ).stdout
        r = json.loads(out.strip().splitlines()[-1])
        print(
            f"{r['frames']:6d} frames at {args.rss_image_size}²: peak RSS "
            f"{r['peak_rss_mib']:.0f} MiB during the loop (before: {r['rss_before_mib']:.0f})"
        )


if __name__ == "__main__":
    main()
