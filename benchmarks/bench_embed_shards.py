"""What joining a sharded store costs (a script, not a test).

A prior of `--episodes` episodes x `--length` frames at `--dim` floats per vector (default:
LIBERO-90's 4,500 demonstrations of ~200 frames at DINOv2's 768), embedded by a stand-in
encoder that costs nothing (its vectors are a function of the frame index), as one store
and as parts of `--per` episodes; then `join_parts`. Prints the parts' total time, the
join's time and rate, and checks the joined bytes against the unsharded store's.

The stand-in makes the embedding itself free, so the figures are the store's own work
(plan, commit, checksums) and the join's copy: on a real encoder the parts' time is the
model's, and the join is what sharding adds after them.

    .venv/bin/python benchmarks/bench_embed_shards.py [--episodes 4500] [--length 200] \
        [--dim 768] [--per 500] [--dir /tmp]
"""

from __future__ import annotations

import argparse
import hashlib
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from collage.data.episode import Camera, Dataset, Episode
from collage.features.base import Encoder
from collage.features.store import embed_dataset, embed_part, join_parts, store_dir


@dataclass(frozen=True)
class _Dim:
    dim: int = 768


class StandIn(Encoder):
    """Vectors from the frame's index stored in its one-pixel image: no model."""

    name, modality, Config = "stand-in", "visual", _Dim

    @property
    def dim(self) -> int:
        return self.config.dim

    def weights_hash(self) -> str:
        return "none"

    def prepare(self, episode, cameras, start, stop):  # type: ignore[no-untyped-def]
        px = episode.cameras["cam"].rgb[start:stop, 0, 0].astype(np.float32)
        return np.repeat(px[:, None, :1], self.dim, axis=2)  # [rows, 1, dim]

    def forward(self, batch: np.ndarray) -> np.ndarray:
        return batch * np.float32(1e-3)


def dataset(episodes: int, length: int) -> Dataset:
    eps = []
    for e in range(episodes):
        rgb = ((np.arange(length) + e) % 251).astype(np.uint8).reshape(length, 1, 1, 1)
        eps.append(
            Episode(
                key=f"ep{e}",
                instruction="",
                actions=np.zeros((length, 1), np.float32),
                ee_pos=np.zeros((length, 3), np.float32),
                cameras={"cam": Camera(rgb=np.repeat(rgb, 3, axis=3))},
            )
        )
    return Dataset(eps, path="memory")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=4500)
    ap.add_argument("--length", type=int, default=200)
    ap.add_argument("--dim", type=int, default=768)
    ap.add_argument("--per", type=int, default=500)
    ap.add_argument("--dir", default=tempfile.gettempdir())
    args = ap.parse_args()
    ds = dataset(args.episodes, args.length)
    enc = StandIn(_Dim(args.dim))
    work = Path(tempfile.mkdtemp(prefix="bench-shards-", dir=args.dir))
    try:
        t = time.perf_counter()
        whole = embed_dataset(ds, enc, work / "whole", progress=False)
        t_whole = time.perf_counter() - t
        gb = whole.vectors.nbytes / 1e9
        t = time.perf_counter()
        parts = [
            embed_part(
                ds, enc, work / "parts", (a, min(args.episodes, a + args.per)), progress=False
            )
            for a in range(0, args.episodes, args.per)
        ]
        t_parts = time.perf_counter() - t
        t = time.perf_counter()
        joined = join_parts(parts, work / "joined")
        t_join = time.perf_counter() - t
        ref = store_dir(work / "whole", ds, enc)

        def digest(p: Path) -> str:
            h = hashlib.blake2b(digest_size=16)
            with open(p, "rb") as f:
                while block := f.read(1 << 24):
                    h.update(block)
            return h.hexdigest()

        same = digest(joined / "vectors.npy") == digest(ref / "vectors.npy")
        print(
            f"store: {args.episodes} episodes x {args.length} frames x {args.dim} = "
            f"{gb:.2f} GB of vectors"
        )
        print(f"unsharded store (stand-in encoder): {t_whole:.1f} s")
        print(f"{len(parts)} parts of {args.per} episodes, one after another: {t_parts:.1f} s")
        print(f"join: {t_join:.1f} s ({gb / t_join:.2f} GB/s, re-hashing every part)")
        print(f"joined vectors.npy identical to the unsharded one: {same}")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
