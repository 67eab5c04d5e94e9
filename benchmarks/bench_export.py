"""Benchmark: exporting a COLLAGE mixture, per 1,000 exported frames, against copying bytes.

Writes a prior and a target as robomimic files (textured RGB frames, one camera, gzip as
the project writes them), materialises two retrieved sets from the prior through
retrieval's own writer (`write_retrieved_set`: padded windows), opens all three lazily
with `open_dataset`, as the CLI will, and times `export_mixture` for

- robomimic (one HDF5, per-frame weights),
- lerobot with video "lossless" (H.264 RGB, qp 0), "h264" (yuv420p crf 18) and "png",

each against the same data copied without re-encoding: `shutil.copy` of the source HDF5
files (what a copy of the materialised run costs) and the raw array bytes (frames,
actions, low-dim) written with `ndarray.tofile` (the least any export can write).
Reports seconds and MB per 1,000 exported frames.

    PYTHONPATH=src .venv/bin/python benchmarks/bench_export.py [--size 84] [--episodes 40]
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from bench_fingerprint import textured_frames


def make(path: Path, episodes: int, steps: int, size: int, seed: int, task: str) -> None:
    from collage.data import Camera, Episode, write_robomimic

    def gen():  # type: ignore[no-untyped-def]
        for e in range(episodes):
            rng = np.random.default_rng(seed * 1000 + e)
            yield Episode(
                key=f"ep{e}",
                instruction=task,
                actions=rng.standard_normal((steps, 7)).astype(np.float32),
                ee_pos=rng.standard_normal((steps, 3)).astype(np.float32),
                low_dim={"joint_pos": rng.standard_normal((steps, 7)).astype(np.float32)},
                cameras={"agentview": Camera(rgb=textured_frames(seed * 1000 + e, steps, size))},
            )

    write_robomimic(path, gen())


def size_of(path: Path) -> int:
    return (
        path.stat().st_size
        if path.is_file()
        else sum(p.stat().st_size for p in path.rglob("*") if p.is_file())
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", type=int, default=84)
    ap.add_argument("--episodes", type=int, default=40, help="prior episodes")
    ap.add_argument("--steps", type=int, default=120)
    ap.add_argument("--matches", type=int, default=40, help="matches per retrieved set")
    args = ap.parse_args()

    from collage.data import open_dataset
    from collage.export import export_mixture
    from collage.retrieval.matches import Match
    from collage.retrieval.materialize import write_retrieved_set

    tmp = Path(tempfile.mkdtemp(prefix="bench_export_"))
    try:
        prior_p, target_p = tmp / "prior.hdf5", tmp / "target.hdf5"
        make(prior_p, args.episodes, args.steps, args.size, 1, "prior task")
        make(target_p, 5, args.steps, args.size, 2, "target task")
        prior = open_dataset(prior_p)
        rng = np.random.default_rng(0)
        sets = {}
        for name in ("motion", "visual"):
            rows = []
            for r in range(args.matches):
                e = int(rng.integers(args.episodes))
                n = int(rng.integers(20, 41))
                s = int(rng.integers(0, args.steps - n))
                rows.append(
                    Match(name, "ep0", 0, 30, str(prior_p), prior[e].key, e, s, s + n, float(r), r)
                )
            write_retrieved_set(tmp / f"{name}.hdf5", rows, prior, frame_stack=2, action_chunk=8)
            sets[name] = open_dataset(tmp / f"{name}.hdf5")
        target = open_dataset(target_p)
        weights = {"motion": 0.6, "visual": 0.4}
        sources = [target_p, tmp / "motion.hdf5", tmp / "visual.hdf5"]

        # Baselines: the same data, copied as it is stored / as raw arrays.
        t0 = time.perf_counter()
        for i, p in enumerate(sources):
            shutil.copy(p, tmp / f"copy_{i}.hdf5")
        copy_s = time.perf_counter() - t0
        copy_b = sum(size_of(tmp / f"copy_{i}.hdf5") for i in range(len(sources)))
        t0 = time.perf_counter()
        n_frames = 0
        with open(tmp / "raw.bin", "wb") as f:
            for ds in (target, *sets.values()):
                for ep in ds:
                    np.asarray(ep.cameras["agentview"].rgb).tofile(f)
                    ep.actions.tofile(f)
                    ep.ee_pos.tofile(f)
                    ep.low_dim["joint_pos"].tofile(f)
                    n_frames += len(ep)
        raw_s = time.perf_counter() - t0
        raw_b = size_of(tmp / "raw.bin")

        k = 1000 / n_frames
        print(
            f"{n_frames} exported frames ({len(target)} target episodes, "
            f"{sum(len(s) for s in sets.values())} retrieved windows), "
            f"{args.size}x{args.size} RGB, 2 retrieved sets"
        )
        print(f"{'what':34s} {'s / 1k frames':>14s} {'MB / 1k frames':>15s}")
        for label, sec, size in (
            ("shutil.copy of the source HDF5s", copy_s, copy_b),
            ("raw arrays (decode + tofile)", raw_s, raw_b),
        ):
            print(f"{label:34s} {sec * k:14.3f} {size * k / 1e6:15.2f}")
        for fmt, video in (
            ("robomimic", ""),
            ("lerobot", "lossless"),
            ("lerobot", "h264"),
            ("lerobot", "png"),
        ):
            out = tmp / f"out_{fmt}_{video}"
            kw = {"video": video} if video else {}
            s = export_mixture(
                target,
                sets,
                "weighted",
                weights,
                out,
                fmt,  # type: ignore[arg-type]
                progress=False,
                **kw,
            )  # type: ignore[arg-type]
            assert s.n_frames == n_frames
            label = f"export {fmt}" + (f" ({video})" if video else "")
            print(f"{label:34s} {s.seconds * k:14.3f} {s.bytes * k / 1e6:15.2f}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
