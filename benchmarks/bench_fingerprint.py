"""Benchmark: what a content fingerprint costs on a large HDF5 file, against embedding it.

Writes one robomimic file with `write_robomimic` (textured 128x128 frames, gzip as the
project writes them; default 100 episodes x 200 frames, about 1 GB of pixels) into a
temporary folder, then times:

- `fingerprint_of(["rgb"])` cold (every stored chunk read and hashed; the file is in the
  page cache, as just written) and warm (the per-file memo: a `stat` per stream);
- `fingerprint_of(["instruction"])` (what a language embedding is keyed by: no pixels);
- decoding every frame (the least any pass over the pixels costs, before a model);
- the visual encoder (efficientnet-lite0, 128x128) on a sample of frames, extrapolated to
  the file: what embedding it costs.

Goal: the cold fingerprint costs a small fraction of decoding, and a far smaller one of
embedding; the warm one is negligible.

    .venv/bin/python benchmarks/bench_fingerprint.py [--episodes 100] [--steps 200]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np


def textured_frames(seed: int, t: int, size: int) -> np.ndarray:
    """Frames that compress like renders do (smooth texture, moving boxes, some noise)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size]
    base = (
        100
        + 60 * np.sin(xx / 7.0 + seed)[..., None] * np.cos(yy / 11.0)[..., None]
        + rng.uniform(-20, 20, 3)
    )
    frames = np.empty((t, size, size, 3), np.uint8)
    for i in range(t):
        img = base.copy()
        x = (i * 2 + seed * 5) % (size - 24)
        img[40:64, x : x + 24] = (200, 40, 40)
        img += rng.normal(0, 3, img.shape)
        frames[i] = np.clip(img, 0, 255).astype(np.uint8)
    return frames


def make_file(path: Path, episodes: int, steps: int, size: int) -> int:
    from tqdm import tqdm

    from collage.data import Camera, Episode, write_robomimic

    def gen():  # one episode in memory at a time
        for e in tqdm(range(episodes), desc="writing", unit="ep"):
            rng = np.random.default_rng(e)
            yield Episode(
                key=f"ep{e}",
                instruction=f"task {e % 10}",
                actions=rng.standard_normal((steps, 7)).astype(np.float32),
                ee_pos=rng.standard_normal((steps, 3)).astype(np.float32),
                cameras={"agentview": Camera(rgb=textured_frames(e, steps, size))},
            )

    write_robomimic(path, gen())
    return episodes * steps


def timed(fn):  # type: ignore[no-untyped-def]
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument(
        "--embed-sample",
        type=int,
        default=256,
        help="frames the visual encoder runs on (its rate is extrapolated)",
    )
    ap.add_argument("--workdir", default=None)
    args = ap.parse_args()
    os.environ["COLLAGE_FINGERPRINT_CACHE"] = "off"  # the in-process memo only: cold is cold

    import torch

    from collage.data import fingerprint as fpmod
    from collage.data import open_dataset
    from collage.features import get_encoder

    with tempfile.TemporaryDirectory(dir=args.workdir) as tmp:
        path = Path(tmp) / "large.hdf5"
        frames = make_file(path, args.episodes, args.steps, args.size)
        size_mb = path.stat().st_size / 2**20
        pixels_mb = frames * args.size * args.size * 3 / 2**20
        old = time.time() - 3600
        os.utime(path, (old, old))  # not "racy": the memo may remember it

        fpmod.MEMO.clear()
        ds = open_dataset(path)
        start = fpmod.STATS["hashed_bytes"]
        _, cold = timed(lambda: ds.fingerprint_of(["rgb"]))
        hashed_mb = (fpmod.STATS["hashed_bytes"] - start) / 2**20
        _, warm = timed(lambda: open_dataset(path).fingerprint_of(["rgb"]))
        _, lang = timed(lambda: open_dataset(path).fingerprint_of(["instruction"]))

        def decode_all() -> None:
            for ep in open_dataset(path):
                rgb = ep.cameras["agentview"].rgb
                for s in range(0, len(rgb), 64):
                    rgb[s : s + 64]

        _, decode = timed(decode_all)

        torch.set_num_threads(max(1, os.cpu_count() or 1))
        enc = get_encoder("visual", image_size=args.size)
        ep = open_dataset(path)[0]
        n = min(args.embed_sample, len(ep))
        enc.encode_rows(enc.prepare(ep, None, 0, 8))  # warm-up
        # prepare (decode, resize) + forward, in batches of 64 as the store runs them
        _, t_embed = timed(
            lambda: [
                enc.encode_rows(enc.prepare(ep, None, i, min(n, i + 64))) for i in range(0, n, 64)
            ]
        )
        units = range(n)
        embed_rate = len(units) / t_embed
        embed_total = frames / embed_rate

    print(
        f"file: {args.episodes} episodes x {args.steps} frames of {args.size}x{args.size} "
        f"= {frames} frames, {pixels_mb:.0f} MiB of pixels, {size_mb:.0f} MiB on disk (gzip)"
    )
    print(
        f"fingerprint rgb, cold:   {cold:7.2f} s  ({hashed_mb:.0f} MiB of stored bytes, "
        f"{hashed_mb / cold:.0f} MiB/s)"
    )
    print(f"fingerprint rgb, warm:   {warm:7.2f} s  (memo: one stat per stream)")
    print(f"fingerprint language:    {lang:7.2f} s  (no pixels read)")
    print(f"decode every frame:      {decode:7.2f} s  ({frames / decode:.0f} frames/s)")
    print(
        f"embed (efficientnet-lite0, {args.size}^2): {embed_rate:.0f} frames/s on "
        f"{torch.get_num_threads()} threads -> {embed_total:.0f} s for the file "
        "(extrapolated)"
    )
    print(
        f"cold fingerprint = {100 * cold / decode:.0f}% of decoding, "
        f"{100 * cold / embed_total:.1f}% of embedding"
    )


if __name__ == "__main__":
    main()
