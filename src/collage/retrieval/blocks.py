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
import ctypes
import mmap
import sys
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


_MADV_DONTNEED = 4  # Linux <sys/mman.h>
_LIBC = ctypes.CDLL(None, use_errno=True) if sys.platform.startswith("linux") else None


def read_rows(vectors: np.ndarray, r0: int, r1: int) -> np.ndarray:
    """Rows [r0, r1) of the prior as a float32 array of their own, and, for a read-only
    memory map, its pages given back to the kernel once copied.

    A scan touches every page of the mapped file, and the kernel counts each one this
    process has mapped as its resident memory until it reclaims it: a 23 GB prior read
    through its map shows ~the machine's free memory as RSS (and competes with other
    processes for it). Copying a block and dropping its mapping (MADV_DONTNEED: the data
    stays in the page cache, a later read faults it back in) bounds RSS by the blocks
    in flight, whatever the prior's size.
    """
    part = vectors[r0:r1]
    if not _is_mapped(part):
        return np.ascontiguousarray(part, dtype=np.float32)
    out = np.array(part, dtype=np.float32)  # a copy even when float32 already
    release_pages(part)
    return out


def _is_mapped(a: np.ndarray) -> bool:
    """Whether `a` views a read-only shared file mapping (np.load(..., mmap_mode="r"));
    a copy-on-write map ("c") would lose its writes to MADV_DONTNEED, so it is not."""
    return isinstance(a, np.memmap) and a.mode == "r" and isinstance(a._mmap, mmap.mmap)


# The kernel maps up to this much around a faulting page of a file map (fault-around,
# debugfs's fault_around_bytes: 64 KiB by default), so
# reading a few rows maps their neighbours too; releasing only the rows read would leave
# those mapped, ~64 KiB per small read (the reference's 30,000 episode reads: ~2 GB).
_FAULT_AROUND = 64 << 10


def release_pages(a: np.ndarray) -> None:
    """Drop from this process the pages around the contiguous view `a` of a read-only file
    map: those it covers, shared boundary pages and the fault-around window included,
    within the map (no-op off Linux). Any row read again later faults back in."""
    if _LIBC is None or not _is_mapped(a) or not a.size or not a.flags.c_contiguous:
        return
    whole = np.frombuffer(a._mmap, dtype=np.uint8)
    m0, m1 = whole.ctypes.data, whole.ctypes.data + whole.nbytes
    del whole
    page = mmap.PAGESIZE
    lo = max(m0, (a.ctypes.data - _FAULT_AROUND) // page * page)
    hi = min(m1, a.ctypes.data + a.nbytes + _FAULT_AROUND)
    if hi > lo:
        _LIBC.madvise(ctypes.c_void_p(lo), ctypes.c_size_t(hi - lo), _MADV_DONTNEED)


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
