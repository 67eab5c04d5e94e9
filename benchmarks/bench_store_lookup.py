"""Benchmark: what opening a large embedding-store entry costs (issue 21, item 1).

Writes one completed embedding store folder (default 60,000 rows x 1280 float32, about
300 MB of vectors; meta.json with 600 episodes; checksums.json as the store commits it)
into a temporary folder, then times `load_embeddings` (which runs the lookup checks,
`collage.integrity.check_on_open`):

- mtime unchanged: sizes, small files hashed, the vectors only `stat`ed;
- mtime moved (an edit in place, `touch`): the vectors re-hashed, from the page cache;
- mtime moved and the file evicted from the page cache (`posix_fadvise DONTNEED`,
  no root needed): the re-hash reads the disk (cold);
- `check_hashes`, what `collage cache verify` does per entry, for comparison.

Goal: the mtime-unchanged lookup costs milliseconds whatever the store's size; the
re-hash costs what reading the file costs.

    .venv/bin/python benchmarks/bench_store_lookup.py [--rows 60000] [--dim 1280]
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np


def make_entry(root: Path, rows: int, dim: int, episodes: int) -> None:
    from collage.atomic import dumps_json
    from collage.features.store import LAYOUT, META, VECTORS
    from collage.integrity import write_manifest

    root.mkdir(parents=True)
    arr = np.lib.format.open_memmap(root / VECTORS, mode="w+", dtype=np.float32, shape=(rows, dim))
    rng = np.random.default_rng(0)
    step = 4096
    for lo in range(0, rows, step):  # incompressible, written a block at a time
        arr[lo : lo + step] = rng.standard_normal((min(step, rows - lo), dim), np.float32)
    arr.flush()
    del arr
    offsets = np.linspace(0, rows, episodes + 1).astype(int).tolist()
    meta = {
        "layout": LAYOUT,
        "n_rows": rows,
        "dim": dim,
        "offsets": offsets,
        "episode_keys": [f"ep{i}" for i in range(episodes)],
        "encoder_id": "bench",
        "dataset_fingerprint": "bench",
        "per_episode": False,
    }
    data = (dumps_json(meta, indent=1) + "\n").encode()
    write_manifest(root, [VECTORS], pending={META: data})
    (root / META).write_bytes(data)


def evict(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
        os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
    finally:
        os.close(fd)


def timed(fn, repeats: int, before=None) -> list[float]:  # type: ignore[no-untyped-def]
    out = []
    for _ in range(repeats):
        if before is not None:
            before()
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rows", type=int, default=60_000)
    ap.add_argument("--dim", type=int, default=1280)
    ap.add_argument("--episodes", type=int, default=600)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()

    from collage.features.store import VECTORS, load_embeddings
    from collage.integrity import check_hashes

    with tempfile.TemporaryDirectory(prefix="bench-lookup-") as tmp:
        root = Path(tmp) / "entry"
        make_entry(root, args.rows, args.dim, args.episodes)
        vectors = root / VECTORS
        size = vectors.stat().st_size

        def lookup() -> None:
            assert load_embeddings(root) is not None

        def touch() -> None:  # a new mtime, the same bytes: the lookup must re-hash
            st = vectors.stat()
            os.utime(vectors, ns=(st.st_atime_ns, st.st_mtime_ns + 1))

        def touch_and_evict() -> None:
            touch()
            evict(vectors)

        rows = [
            ("lookup, mtime unchanged", timed(lookup, args.repeats * 4)),
            ("lookup, mtime moved (re-hash, page cache)", timed(lookup, args.repeats, touch)),
            (
                "lookup, mtime moved, evicted (re-hash, cold)",
                timed(lookup, args.repeats, touch_and_evict),
            ),
            (
                "check_hashes (cache verify), page cache",
                timed(lambda: check_hashes(root), args.repeats),
            ),
        ]
        print(
            f"entry: {args.rows} x {args.dim} float32 vectors, {size / 2**20:.0f} MiB; "
            f"{args.episodes} episodes in meta.json; cpus={os.cpu_count()}, "
            f"load={os.getloadavg()[0]:.1f}"
        )
        for name, secs in rows:
            med = statistics.median(secs)
            rate = f"  ({size / 2**20 / med:,.0f} MiB/s)" if med > 0.05 else ""
            print(f"  {name:<48} median {med * 1e3:9.2f} ms  min {min(secs) * 1e3:9.2f} ms{rate}")


if __name__ == "__main__":
    main()
