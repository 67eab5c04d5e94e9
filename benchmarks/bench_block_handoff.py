"""Why S-DTW's CPU blocks run side by side (`collage.retrieval.blocks`): the recurrence
kernel on one block, alone and right after the block's threaded GEMM, and a dozen blocks
run both ways against the GEMMs alone (the floor).

    .venv/bin/python benchmarks/bench_block_handoff.py [--blocks 12] [--reps 3]

Sizes are those of the full benchmark's blocks: 1,000 query rows (20 queries of 50
frames), 21,800 prior rows of d = 768 (64 MiB), 200-frame episodes.
"""

from __future__ import annotations

import argparse
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from collage.retrieval import kernels
from collage.retrieval.blocks import block_threads, single_threaded_blas


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--blocks", type=int, default=12)
    ap.add_argument("--reps", type=int, default=3)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    x = rng.standard_normal((1000, 768), dtype=np.float32)
    rows, m = 21_800, 200
    ys = [rng.standard_normal((rows, 768), dtype=np.float32) for _ in range(args.blocks)]
    ep_lo = np.arange(0, rows - m + 1, m, dtype=np.int64)
    ep_hi = ep_lo + m
    seg_hi = np.arange(50, 1001, 50, dtype=np.int64)
    seg_lo = seg_hi - 50
    xx = np.einsum("ij,ij->i", x, x).astype(np.float32)

    def block(y: np.ndarray, k: kernels.Kernels) -> tuple[np.ndarray, np.ndarray]:
        yy = k.sqnorms(y).astype(np.float32)
        return k.block_sdtw(x @ y.T, xx, yy, seg_lo, seg_hi, ep_lo, ep_hi, 0, False)

    block(ys[0], kernels.PARALLEL)  # compile
    block(ys[0], kernels.SERIAL)
    g = x @ ys[0].T
    yy0 = kernels.sqnorms(ys[0]).astype(np.float32)

    def kernel() -> float:
        t = time.perf_counter()
        kernels.block_sdtw(g, xx, yy0, seg_lo, seg_hi, ep_lo, ep_hi, 0, False)
        return time.perf_counter() - t

    for _ in range(args.reps):
        time.sleep(0.5)  # let BLAS's threads go idle
        alone = kernel()
        t = time.perf_counter()
        x @ ys[0].T
        gemm = time.perf_counter() - t
        after = kernel()
        print(
            f"one block: kernel alone {alone:.3f} s, GEMM {gemm:.3f} s, "
            f"kernel right after the GEMM {after:.3f} s"
        )
    for _ in range(args.reps):
        t = time.perf_counter()
        for y in ys:
            block(y, kernels.PARALLEL)
        one_after_other = time.perf_counter() - t
        t = time.perf_counter()
        with single_threaded_blas(), ThreadPoolExecutor(block_threads()) as pool:
            list(pool.map(lambda y: block(y, kernels.SERIAL), ys))
        side_by_side = time.perf_counter() - t
        t = time.perf_counter()
        for y in ys:
            x @ y.T
        floor = time.perf_counter() - t
        print(
            f"{args.blocks} blocks: one after another {one_after_other / floor:.2f}x the "
            f"GEMMs alone, side by side on {block_threads()} threads {side_by_side / floor:.2f}x "
            f"(GEMMs {floor:.2f} s)"
        )


if __name__ == "__main__":
    main()
