"""Numba kernels of the fast path: squared norms, and the S-DTW recurrence with the frame
distance fused in, over every episode of a prior block at once (parallel over episodes).

Each kernel is compiled twice (`PARALLEL`: parallel over episodes; `SERIAL`: one thread,
without the GIL, for blocks that run side by side: `blocks.map_blocks`).

The fast pass computes float32 costs only — no start tracking, so the `strap` row update
is branch-free and vectorises. Exact costs, starts and ends of the final top-K come from
the float64 per-pair reference (`sdtw.sdtw_pair`); `engine.error_radius` bounds the gap.
Distances come from a float32 cross-term g = x·y as sqrt(max(‖x‖² + ‖y‖² − 2g, 0)).
"""

from __future__ import annotations

import types
from typing import NamedTuple

import numba as nb
import numpy as np

_F32_ZERO = np.float32(0.0)
_F32_TWO = np.float32(2.0)


def _sqnorms(y: np.ndarray) -> np.ndarray:
    """Row-wise ‖y‖² in float64 (the embeddings stay float32)."""
    n, d = y.shape
    out = np.empty(n)
    for r in nb.prange(n):
        acc = 0.0
        for k in range(d):
            v = np.float64(y[r, k])
            acc += v * v
        out[r] = acc
    return out


@nb.njit(cache=True, inline="always")
def _sq(g, xx, yy):  # type: ignore[no-untyped-def]
    v = xx + yy - _F32_TWO * g
    return v if v > _F32_ZERO else _F32_ZERO


@nb.njit(cache=True, inline="always")
def _dist(g, xx, yy, squared):  # type: ignore[no-untyped-def]
    v = _sq(g, xx, yy)
    return v if squared else np.sqrt(v)


@nb.njit(cache=True)
def _strap_row(g, xr, yy, squared, prev, cur):  # type: ignore[no-untyped-def]
    """Steps (1,1) and (1,2): no dependency along the row (unreachable cells stay inf)."""
    m = g.shape[0]
    cur[0] = np.inf
    if m > 1:
        cur[1] = _dist(g[1], xr, yy[1], squared) + prev[0]
    for j in range(2, m):
        cur[j] = _dist(g[j], xr, yy[j], squared) + min(prev[j - 1], prev[j - 2])


@nb.njit(cache=True)
def _symmetric_row(g, xr, yy, squared, prev, cur):  # type: ignore[no-untyped-def]
    """Steps (1,1), (1,0), (0,1): the horizontal step makes the row a sequential scan."""
    m = g.shape[0]
    cur[0] = _dist(g[0], xr, yy[0], squared) + prev[0]
    for j in range(1, m):
        best = min(prev[j], prev[j - 1], cur[j - 1])
        cur[j] = _dist(g[j], xr, yy[j], squared) + best


@nb.njit(cache=True)
def _low_row(g, xr, yy, low):  # type: ignore[no-untyped-def]
    """low[j] = min(low[j], squared distance of cell j), the values the recurrence used;
    a pass of its own, as the recurrence loses its vectorisation with it inside."""
    for j in range(g.shape[0]):
        v = xr + yy[j] - _F32_TWO * g[j]  # unclamped: min(low, v) then clamps (in `block_sdtw`)
        lj = low[j]
        low[j] = v if v < lj else lj


def _block_sdtw(
    g: np.ndarray,
    xx: np.ndarray,
    yy: np.ndarray,
    seg_lo: np.ndarray,
    seg_hi: np.ndarray,
    ep_lo: np.ndarray,
    ep_hi: np.ndarray,
    pattern: int,
    squared: bool,
) -> tuple[np.ndarray, np.ndarray]:
    """Float32 S-DTW cost of every query segment in every episode of the block: [S, E],
    and the smallest computed squared frame distance of each pair: [S, E].

    g: [Q_rows, B] float32 cross-terms; xx [Q_rows], yy [B]: float32 squared norms;
    segment s owns rows seg_lo[s]:seg_hi[s]; episode e owns columns ep_lo[e]:ep_hi[e].
    pattern 0 = strap, 1 = symmetric. Unmatchable pairs are inf.
    """
    n_seg = seg_lo.shape[0]
    n_ep = ep_lo.shape[0]
    cost = np.full((n_seg, n_ep), np.inf, dtype=np.float32)
    low = np.full((n_seg, n_ep), np.inf, dtype=np.float32)
    for e in nb.prange(n_ep):
        c0 = ep_lo[e]
        m = ep_hi[e] - c0
        if m <= 0:
            continue
        prev = np.empty(m, dtype=np.float32)
        cur = np.empty(m, dtype=np.float32)
        col_low = np.empty(m, dtype=np.float32)
        yy_e = yy[c0 : c0 + m]
        for s in range(n_seg):
            r0 = seg_lo[s]
            n = seg_hi[s] - r0
            if pattern == 0 and m < n:
                continue
            g0 = g[r0, c0 : c0 + m]
            for j in range(m):
                col_low[j] = xx[r0] + yy_e[j] - _F32_TWO * g0[j]
                prev[j] = _dist(g0[j], xx[r0], yy_e[j], squared)
            for i in range(1, n):
                r = r0 + i
                g_r = g[r, c0 : c0 + m]
                if pattern == 0:
                    _strap_row(g_r, xx[r], yy_e, squared, prev, cur)
                else:
                    _symmetric_row(g_r, xx[r], yy_e, squared, prev, cur)
                _low_row(g_r, xx[r], yy_e, col_low)
                prev, cur = cur, prev
            cost[s, e] = prev.min()
            lo = col_low.min()
            low[s, e] = lo if lo > _F32_ZERO else _F32_ZERO
    return cost, low


def _block_rowmin_bound(
    g: np.ndarray,
    xx: np.ndarray,
    yy: np.ndarray,
    seg_lo: np.ndarray,
    seg_hi: np.ndarray,
    ep_lo: np.ndarray,
    ep_hi: np.ndarray,
    slack: np.ndarray,
) -> np.ndarray:
    """Σ_i max(0, min_j d(x_i, y_j) − slack[s, e]) per segment s and episode e: [S, E].

    Every S-DTW path visits every query row, so the sum of the rows' nearest-frame
    distances bounds the cost from below; a reduction, far cheaper than the recurrence.
    """
    n_seg = seg_lo.shape[0]
    n_ep = ep_lo.shape[0]
    out = np.zeros((n_seg, n_ep), dtype=np.float64)
    for e in nb.prange(n_ep):
        c0 = ep_lo[e]
        m = ep_hi[e] - c0
        if m <= 0:
            continue
        yy_e = yy[c0 : c0 + m]
        for s in range(n_seg):
            acc = 0.0
            for r in range(seg_lo[s], seg_hi[s]):
                row = g[r, c0 : c0 + m]
                best = np.inf
                for j in range(m):
                    v = yy_e[j] - _F32_TWO * row[j]
                    best = v if v < best else best
                v = xx[r] + best
                d = np.float64(np.sqrt(v if v > _F32_ZERO else _F32_ZERO)) - slack[s, e]
                if d > 0.0:
                    acc += d
            out[s, e] = acc
    return out


def _compile(fn: types.FunctionType, *, parallel: bool) -> nb.core.dispatcher.Dispatcher:
    """fn compiled parallel or serial. numba's on-disk cache names an entry by the
    function's module and qualified name, not by its flags, so each variant gets a name of
    its own (the same name would load the other variant's machine code)."""
    name = fn.__name__.lstrip("_") + ("" if parallel else "_serial")
    variant = types.FunctionType(fn.__code__, fn.__globals__, name, fn.__defaults__)
    variant.__qualname__ = name
    variant.__doc__ = fn.__doc__
    return nb.njit(parallel=parallel, nogil=True, cache=True)(variant)


class Kernels(NamedTuple):
    """One compiled variant of every block kernel."""

    sqnorms: nb.core.dispatcher.Dispatcher
    block_sdtw: nb.core.dispatcher.Dispatcher
    block_rowmin_bound: nb.core.dispatcher.Dispatcher


_KERNELS = (_sqnorms, _block_sdtw, _block_rowmin_bound)
PARALLEL = Kernels(*(_compile(f, parallel=True) for f in _KERNELS))
SERIAL = Kernels(*(_compile(f, parallel=False) for f in _KERNELS))
sqnorms, block_sdtw, block_rowmin_bound = PARALLEL
