"""Benchmark: a retrieved set's size and write time by what it stores (`Frames`).

Writes a prior as a robomimic file at a camera resolution (default 480x640: smooth
scenes with sensor noise, gzip as the project writes them), draws random padded windows
from it and materialises them with retrieval's own writer (`write_retrieved_set`) three
ways: every camera at the prior's resolution (what every set stored before), no camera
frames (a low-dim policy), and one camera at the policy's size. Then loads each set as
training does (`build_store`) and checks the trainer's arrays agree. Reports MB and wall
/ CPU seconds per variant.

    PYTHONPATH=src .venv/bin/python benchmarks/bench_retrieved_frames.py \\
        [--episodes 20] [--steps 100] [--height 480] [--width 640] [--matches 12] [--size 84]
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

CAMERA = "agentview"


def scene(rng: np.random.Generator, t: int, h: int, w: int) -> np.ndarray:
    """Frames that compress like renders do: a lit spot moving over gradients, noise."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    path = np.cumsum(rng.normal(0, 0.02, (t, 2)), axis=0)
    out = np.empty((t, h, w, 3), np.uint8)
    for i in range(t):
        cx, cy = w / 2 + w / 3 * path[i, 0], h / 2 + h / 3 * path[i, 1]
        spot = np.clip(255 - 0.6 * np.hypot(xx - cx, yy - cy), 0, 255)
        img = np.stack([spot, xx / w * 255, yy / h * 255], axis=-1)
        img += rng.integers(-3, 4, (h, w, 1))
        out[i] = np.clip(img, 0, 255).astype(np.uint8)
    return out


def make_prior(path: Path, episodes: int, steps: int, h: int, w: int) -> None:
    from collage.data import Camera, Episode, write_robomimic

    def gen():  # type: ignore[no-untyped-def]
        for e in range(episodes):
            rng = np.random.default_rng(e)
            yield Episode(
                key=f"demo_{e}",
                instruction="open the door",
                actions=rng.standard_normal((steps, 4)).astype(np.float32),
                ee_pos=rng.standard_normal((steps, 3)).astype(np.float32),
                low_dim={"joint": rng.standard_normal((steps, 7)).astype(np.float32)},
                cameras={CAMERA: Camera(rgb=scene(rng, steps, h, w))},
            )

    write_robomimic(path, gen())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--matches", type=int, default=12)
    ap.add_argument("--span", type=int, default=25, help="frames per match")
    ap.add_argument("--size", type=int, default=84, help="the policy's image_size")
    ap.add_argument("--tmp", default=None, help="folder for the files (default: a temp one)")
    args = ap.parse_args()

    from collage.data import open_dataset
    from collage.policy.windows import build_store
    from collage.retrieval.matches import Match
    from collage.retrieval.materialize import Frames, write_retrieved_set

    tmp = Path(tempfile.mkdtemp(prefix="bench_frames_", dir=args.tmp))
    try:
        t0 = time.perf_counter()
        make_prior(tmp / "prior.hdf5", args.episodes, args.steps, args.height, args.width)
        mb = (tmp / "prior.hdf5").stat().st_size / 1e6
        print(f"prior: {mb:.0f} MB in {time.perf_counter() - t0:.0f} s")
        prior = open_dataset(tmp / "prior.hdf5")
        rng = np.random.default_rng(0)
        rows = []
        for r in range(args.matches):
            e = int(rng.integers(0, args.episodes))
            s = int(rng.integers(0, args.steps - args.span))
            rows.append(Match("m", "t", 0, 1, "prior", f"demo_{e}", e, s, s + args.span, 0.0, r))
        stores = {}
        variants = {
            "every camera": Frames(),
            "low-dim policy": Frames(()),
            f"{CAMERA} at {args.size}": Frames((CAMERA,), args.size),
        }
        for name, frames in variants.items():
            out = tmp / f"{len(stores)}.hdf5"
            w0, c0 = time.perf_counter(), time.process_time()
            write_retrieved_set(out, rows, prior, frame_stack=10, action_chunk=16, frames=frames)
            wall, cpu = time.perf_counter() - w0, time.process_time() - c0
            print(f"{name:<22} {out.stat().st_size / 1e6:9.2f} MB  {wall:6.2f} s  {cpu:6.2f} CPU s")
            cams = [CAMERA] if frames.cameras != () else []
            stores[name] = build_store(
                [open_dataset(out)], ["ee_pos", "joint"], cams, args.size, progress=False
            )
        full, lean = stores["every camera"], stores[f"{CAMERA} at {args.size}"]
        same = np.array_equal(full.images[CAMERA], lean.images[CAMERA]) and np.array_equal(
            full.low_dim, lean.low_dim
        )
        print(f"trainer's arrays equal (every camera vs {CAMERA} at {args.size}): {same}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
