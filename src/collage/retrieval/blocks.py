"""The prior in blocks of whole episodes, and how the CPU path runs over them.

Each block is one float32 GEMM followed by a numba kernel. Run one after another, the two
thread pools take turns: OpenBLAS's threads spin for a while after each product and steal
the cores from the kernel that follows (measured: the recurrence takes twice as long right
after a GEMM as alone). So several blocks run at once instead, one per thread, each
product on one BLAS thread and each kernel serial (it drops the GIL): one pool, no hand-off.
A lone block keeps every thread inside its product and its parallel kernel.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

import numba
import numpy as np

from collage.progress import track
from collage.retrieval import kernels

T = TypeVar("T")
Block = tuple[int, int]


def single_threaded_blas() -> contextlib.AbstractContextManager[object]:
    """BLAS on one thread for many small per-pair products: threaded OpenBLAS spends far
    longer waking threads than computing a 50 x 200 product (100x slower when the cores
    are busy)."""
    from threadpoolctl import threadpool_limits

    return threadpool_limits(1, user_api="blas")


def episode_blocks(offsets: np.ndarray, max_rows: int) -> list[Block]:
    """Consecutive episode ranges [e0, e1) of at most max_rows frames (or one long episode)."""
    blocks: list[Block] = []
    e0 = 0
    n_ep = len(offsets) - 1
    while e0 < n_ep:
        e1 = e0 + 1
        while e1 < n_ep and offsets[e1 + 1] - offsets[e0] <= max_rows:
            e1 += 1
        blocks.append((e0, e1))
        e0 = e1
    return blocks


def block_columns(offsets: np.ndarray, e0: int, e1: int) -> tuple[int, int, np.ndarray, np.ndarray]:
    """Rows [r0, r1) of episodes [e0, e1), and each episode's columns [ep_lo, ep_hi) in them."""
    r0, r1 = int(offsets[e0]), int(offsets[e1])
    ep_lo = (offsets[e0:e1] - r0).astype(np.int64)
    ep_hi = (offsets[e0 + 1 : e1 + 1] - r0).astype(np.int64)
    return r0, r1, ep_lo, ep_hi


def episode_norm_max(sq: np.ndarray, ep_lo: np.ndarray, ep_hi: np.ndarray) -> np.ndarray:
    """Each episode's largest row norm from its rows' squared norms (0 for an empty one)."""
    out = np.zeros(len(ep_lo))
    nonempty = ep_hi > ep_lo
    if nonempty.any():
        out[nonempty] = np.sqrt(np.maximum.reduceat(sq, ep_lo[nonempty]))
    return out


def block_threads() -> int:
    """Threads the blocks may use: numba's count for the calling thread (a stage's budget)."""
    return max(1, int(numba.get_num_threads()))


def map_blocks(
    fn: Callable[[int, int, kernels.Kernels], T],
    blocks: Sequence[Block],
    *,
    desc: str,
    progress: bool,
) -> Iterator[tuple[Block, T]]:
    """(block, fn(a, b, kernels)) for every block [a, b) (of episodes, or of rows), in
    order, with the kernels fn must use.

    fn runs on up to `block_threads()` threads at once, so it returns its results rather
    than writing shared state; at most that many blocks' intermediates (a GEMM's
    cross-terms) are alive at a time.
    """
    workers = min(len(blocks), block_threads())
    bar = dict(desc=desc, unit="block", disable=not progress, leave=False)
    if workers <= 1:
        for e0, e1 in track(blocks, **bar):  # type: ignore[arg-type]
            yield (e0, e1), fn(e0, e1, kernels.PARALLEL)
        return
    with single_threaded_blas(), ThreadPoolExecutor(workers) as pool:
        try:
            done = pool.map(lambda b: fn(b[0], b[1], kernels.SERIAL), blocks)
            yield from zip(blocks, track(done, total=len(blocks), **bar), strict=True)  # type: ignore[arg-type]
        finally:  # the caller stopped early (e.g. a damaged block): drop the blocks not begun
            pool.shutdown(cancel_futures=True)
