"""S-DTW at DROID scale (30,000 episodes of ~250 frames, ~7.5M frames, d = 768) beside the
LIBERO-90-sized prior (4,500 x ~200, ~900k frames), in one run, one JSON line per
measurement (`collage bench sdtw`'s fields, plus "mode").

    nice -n 19 .venv/bin/python benchmarks/bench_sdtw_droid.py --workdir /tmp/droid

Each synthetic prior is written once as an embedding store under --workdir (float32: the
store's only dtype; 7.5M x 768 is 23 GB), measured with the engine's automatic pruning and
with --prune-dims 0, and deleted before the next size. A size is refused (UserError)
unless the disk keeps --min-free-gb free after its store is written.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import sys
from pathlib import Path

from collage.atomic import free_bytes
from collage.errors import UserError
from collage.retrieval.bench import BenchConfig, as_dict, run_bench

SIZES = {"tiny": (60, 100), "libero90": (4500, 200), "droid": (30000, 250)}  # tiny: a smoke run


def _check_disk(workdir: Path, cfg: BenchConfig, min_free_gb: float) -> None:
    need = cfg.episodes * cfg.mean_len * cfg.dim * 4
    free = free_bytes(workdir)
    if free is not None and free - need < min_free_gb * 2**30:
        raise UserError(
            f"--workdir {workdir}: {free / 2**30:.1f} GiB free; the {cfg.episodes}-episode "
            f"store needs {need / 2**30:.1f} GiB and {min_free_gb:g} GiB must stay free"
        )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workdir", required=True, type=Path)
    ap.add_argument("--sizes", default="libero90,droid", help=f"of {sorted(SIZES)}")
    ap.add_argument("--modes", default="auto,0", help="prune dims: auto and/or numbers")
    ap.add_argument("--queries", type=int, default=20)
    ap.add_argument("--k", type=int, default=25)
    ap.add_argument("--reference-queries", type=int, default=3)
    ap.add_argument("--shards", type=int, default=3)
    ap.add_argument("--min-free-gb", type=float, default=15.0)
    args = ap.parse_args(argv)
    try:
        if not args.workdir.is_dir():
            raise UserError(f"--workdir {args.workdir}: no such folder")
        for size in args.sizes.split(","):
            if size not in SIZES:
                raise UserError(f"--sizes: {size!r} is not one of {sorted(SIZES)}")
            episodes, mean_len = SIZES[size]
            store = args.workdir / f"prior-{size}"
            base = BenchConfig(
                episodes=episodes,
                mean_len=mean_len,
                queries=args.queries,
                k=args.k,
                reference_queries=args.reference_queries,
                keep_prior=str(store),
            )
            _check_disk(args.workdir, base, args.min_free_gb)
            try:
                for i, mode in enumerate(args.modes.split(",")):
                    dims = None if mode == "auto" else int(mode)
                    # the checks (reference, shards) once per size: the top-K is the same
                    cfg = dataclasses.replace(
                        base,
                        prune_dims=dims,
                        shards=args.shards if i == 0 else 1,
                        reference_queries=args.reference_queries if i == 0 else 1,
                    )
                    r = as_dict(run_bench(cfg, args.workdir, progress=False))
                    print(json.dumps({"size": size, "mode": mode, **r}), flush=True)
            finally:
                shutil.rmtree(store, ignore_errors=True)
    except UserError as err:
        print(f"bench_sdtw_droid: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
