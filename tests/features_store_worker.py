"""Run by test_store.py in a subprocess that the test kills with SIGKILL mid-run.

Usage: python features_store_worker.py CACHE_DIR. Frames load through a slow LazyArray
(a sleep per read stands in for video decoding) so the run lasts long enough to be
killed between and inside shard commits.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from collage.data.episode import Dataset, LazyArray
from collage.features import embed_dataset, get_encoder
from features_helpers import make_dataset

SHARD_ROWS = 4
BATCH_SIZE = 3


def slow_dataset(delay: float) -> Dataset:
    ds = make_dataset(5, t=12, size=32)
    for ep in ds:
        for cam in ep.cameras.values():
            frames = np.asarray(cam.rgb)

            def load(index: object, frames: np.ndarray = frames) -> np.ndarray:
                time.sleep(delay)
                return frames[index]

            cam.rgb = LazyArray(frames.shape, np.uint8, load)
    return ds


def encoder():  # type: ignore[no-untyped-def]
    return get_encoder("visual", image_size=32)


def main() -> None:
    import torch

    torch.set_num_threads(1)  # as the test process does: same threads, same bits
    delay = float(sys.argv[2]) if len(sys.argv) > 2 else 0.05
    embed_dataset(
        slow_dataset(delay),
        encoder(),
        sys.argv[1],
        batch_size=BATCH_SIZE,
        shard_rows=SHARD_ROWS,
        progress=False,
    )


if __name__ == "__main__":
    main()
