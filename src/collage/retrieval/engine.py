"""Exact top-K S-DTW of many query segments against a (memory-mapped) prior.

Fast path: all query rows are multiplied against the prior in blocks of whole episodes
(one float32 GEMM per block, so memory stays at one block of the prior plus one block of
cross-terms; a memory-mapped prior's pages are given back once a block is copied:
`blocks.read_rows`), then the float32 S-DTW recurrence runs over every episode of the block at
once with the distance fused in, costs only (`kernels.block_sdtw`, or the torch path on a
device). Optionally episodes are first pruned by an exact lower bound (`prune.py`).

Exactness: float32 cross-terms perturb each frame distance by a bounded amount (the
standard dot-product error bound γ_D·‖x‖‖y‖), so each pair's fast cost lies within a
computable radius of its float64 cost (`error_radius`). Every episode whose lower end can
still reach the K-th smallest upper end is re-scored with the float64 per-pair reference
(`sdtw.sdtw_pair`) and the top-K is taken from those float64 results. The returned top-K
therefore equals the per-pair float64 reference's, costs, starts and ends included.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from collage.errors import UserError
from collage.progress import track
from collage.retrieval import kernels, prune
from collage.retrieval.blocks import (
    block_columns,
    episode_blocks,
    episode_norm_max,
    map_blocks,
    read_rows,
    single_threaded_blas,
)
from collage.retrieval.prune import Projection
from collage.retrieval.sdtw import SDTWParams, sdtw_pair

log = logging.getLogger(__name__)

_U32 = 2.0**-24
_U64 = 2.0**-53


@dataclass(frozen=True, order=True)
class Hit:
    """One match of a query segment: ordered by (cost, episode, start), the tie-break."""

    cost: float
    episode: int
    start: int
    end: int


def _gamma(n: int, u: float) -> float:
    return n * u / (1.0 - n * u)


class NonFiniteVectors(UserError):
    """NaN or inf in embeddings, of the `role` "prior" or "target": from the data, or a
    cached store changed since it was written; a caller that knows the store names it."""

    def __init__(self, message: str, role: str) -> None:
        super().__init__(message)
        self.role = role


def check_vectors(name: str, vectors: np.ndarray, dim: int | None = None) -> None:
    """Reject what would silently give wrong matches: wrong rank, dimension, NaN/inf.

    (The prior is checked block by block during the scan instead: a NaN or inf makes its
    row's float64 squared norm non-finite.)"""
    if vectors.ndim != 2:
        raise UserError(f"{name}: expected a [frames, dim] array, got shape {vectors.shape}")
    if dim is not None and vectors.shape[1] != dim:
        raise UserError(
            f"{name}: embedding dimension {vectors.shape[1]} does not match the prior's {dim}"
            " (were both embedded with the same encoder?)"
        )
    # Scan in chunks so a memory-mapped prior is never loaded whole.
    step = max(1, (64 << 20) // max(1, vectors.shape[1] * vectors.itemsize))
    for lo in range(0, vectors.shape[0], step):
        if not np.isfinite(vectors[lo : lo + step]).all():
            raise NonFiniteVectors(f"{name}: embeddings contain NaN or infinite values", "target")


@dataclass(frozen=True)
class EngineOptions:
    """backend: "numba" (CPU) or "torch" (any torch device); block_bytes: prior rows per
    block; query_rows: most query rows in one GEMM; exact: float64 re-rank with the error
    radius (else only the k best float32 costs are re-scored); prune_dims: > 0 skips
    episodes by an exact lower bound from a PCA projection to that many dimensions
    (`prune.py`; Euclidean cost, exact mode), 0 never prunes, None (the default) prunes
    to `AUTO_PRUNE_DIMS` where the prior is large enough for the projection to pay off
    (`auto_prune_dims`). Pruning never changes the result, only the time."""

    backend: str = "numba"
    device: str = "cpu"
    block_bytes: int = 64 << 20
    query_rows: int = 4096
    exact: bool = True
    progress: bool = True
    prune_dims: int | None = None


# Measured with `collage bench sdtw` (4,500 episodes, 901k frames, d = 768, 2 cores;
# docs/retrieval.md): 0.59 s per query unpruned, 0.15 s with 64 dimensions (plus a 2.2 s
# build). On small priors neither the build nor the per-query scans are won back.
AUTO_PRUNE_DIMS = 64
RESCORE_THREADS = min(4, os.cpu_count() or 1)  # float64 re-score pairs in parallel
AUTO_PRUNE_MIN_FRAMES = 200_000


def auto_prune_dims(vectors: np.ndarray, options: EngineOptions) -> int:
    """The projection size `search` uses: the explicit option, else the automatic choice."""
    if options.prune_dims is not None:
        return options.prune_dims
    large = vectors.shape[0] >= AUTO_PRUNE_MIN_FRAMES and vectors.shape[1] > AUTO_PRUNE_DIMS
    return AUTO_PRUNE_DIMS if large else 0


def search(
    queries: Sequence[np.ndarray],
    vectors: np.ndarray,
    offsets: np.ndarray,
    k: int | Sequence[int],
    params: SDTWParams | None = None,
    options: EngineOptions | None = None,
    projection: Projection | None = None,
) -> list[list[Hit]]:
    """Top-k matches (one per episode at most) of each query segment in the prior.

    queries: segments [n_i, D] float32; vectors/offsets: the prior (see FrameEmbeddings);
    k: per query (an int applies to all). projection: a prebuilt `prune.Projection` of
    this prior to reuse across calls (with prune_dims). Returns hits sorted by (cost,
    episode, start).
    """
    params = params or SDTWParams()
    options = options or EngineOptions()
    offsets = np.asarray(offsets, dtype=np.int64)
    ks = [int(k)] * len(queries) if isinstance(k, int | np.integer) else [int(v) for v in k]
    if len(ks) != len(queries):
        raise ValueError("k must be an int or one value per query")
    if not queries:
        return []
    dim = int(vectors.shape[1])
    qs = [np.ascontiguousarray(q, dtype=np.float32) for q in queries]
    for i, q in enumerate(qs):
        if q.ndim != 2 or len(q) == 0:
            raise UserError(f"query segment {i}: empty or not a [frames, dim] array")
        check_vectors(f"query segment {i}", q, dim)
    out: list[list[Hit]] = [[] for _ in qs]
    groups = _group_rows(qs, range(len(qs)), options.query_rows)
    prune_dims = auto_prune_dims(vectors, options)
    if (prune_dims > 0 or projection is not None) and options.exact and prune.supported(params):
        if projection is None:
            projection = prune.build_projection(
                vectors, offsets, prune_dims, progress=options.progress
            )
        if projection.projected.shape[0] != vectors.shape[0] or projection.basis.shape[1] != dim:
            raise ValueError("projection was built for another prior")
        pending = []
        for group in groups:
            res = _search_pruned(
                [qs[i] for i in group],
                [ks[i] for i in group],
                vectors,
                offsets,
                params,
                options,
                projection,
            )
            for qi, hits in zip(group, res, strict=True):
                if hits is None:
                    pending.append(qi)
                else:
                    out[qi] = hits
        groups = _group_rows(qs, pending, options.query_rows)
    for group in groups:
        costs, y_max, low = _scan([qs[i] for i in group], vectors, offsets, params, options)
        for gi, qi in enumerate(group):
            out[qi] = _select(
                qs[qi],
                costs[gi],
                y_max,
                low[gi],
                vectors,
                offsets,
                ks[qi],
                params,
                options.exact,
            )
    return out


def _group_rows(qs: list[np.ndarray], which: Sequence[int], max_rows: int) -> list[list[int]]:
    """Consecutive queries grouped so one GEMM covers at most max_rows query rows."""
    groups: list[list[int]] = []
    rows = 0
    for i in which:
        if not groups or (groups[-1] and rows + len(qs[i]) > max_rows):
            groups.append([])
            rows = 0
        groups[-1].append(i)
        rows += len(qs[i])
    return groups


def _path_len(params: SDTWParams, n: int, lengths: np.ndarray) -> np.ndarray:
    return np.full(lengths.shape, n) if params.pattern == "strap" else n + lengths - 1


def _rescore(
    q: np.ndarray, eps: np.ndarray, vectors: np.ndarray, offsets: np.ndarray, params: SDTWParams
) -> list[Hit]:
    """Float64 per-pair reference of q in each episode of eps, pairs spread over threads
    (each product on one BLAS thread: many small ones; numba's recurrence drops the GIL)."""

    def one(e: int) -> Hit | None:
        a = sdtw_pair(q, read_rows(vectors, int(offsets[e]), int(offsets[e + 1])), params)
        return None if a is None else Hit(a.cost, int(e), a.start, a.end)

    workers = min(RESCORE_THREADS, len(eps))
    with single_threaded_blas():
        if workers <= 1:
            found = [one(int(e)) for e in eps]
        else:
            with ThreadPoolExecutor(workers) as pool:
                found = list(pool.map(one, [int(e) for e in eps]))
    return [h for h in found if h is not None]


def _search_pruned(
    qs: list[np.ndarray],
    ks: list[int],
    vectors: np.ndarray,
    offsets: np.ndarray,
    params: SDTWParams,
    options: EngineOptions,
    proj: Projection,
) -> list[list[Hit] | None]:
    """Top-k via lower bounds; None for a query whose bound prunes too little (the caller
    runs those through the full scan)."""
    bounds = prune.lower_bounds(
        qs, proj, offsets, block_bytes=options.block_bytes, progress=options.progress
    )
    lengths_all = np.diff(offsets)
    quiet = dataclasses.replace(options, progress=False)
    out: list[list[Hit] | None] = []
    for qi, q in enumerate(qs):
        k = ks[qi]
        need = len(q) if params.pattern == "strap" else 1
        finite = np.flatnonzero(lengths_all >= need)
        if k <= 0 or finite.size == 0:
            out.append([])
            continue
        lb = bounds[qi][finite]
        order = np.lexsort((finite, lb))
        first = finite[order[: k + max(16, k)]]
        # The float32 pass on the most promising episodes gives the k-th upper end tau;
        # an episode whose bound exceeds it cannot be in the top-k (its float64 cost is
        # above the bound, so strictly above the k-th cost: no tie is lost).
        c_first, r_first = _fast_costs(q, first, vectors, offsets, params, quiet)
        tau = _kth(c_first + r_first, k)
        keep = lb <= tau
        keep[order[: len(first)]] = False
        surv = finite[keep]
        if surv.size > 0.3 * finite.size:
            out.append(None)
            continue
        c_surv, r_surv = _fast_costs(q, surv, vectors, offsets, params, quiet)
        eps = np.concatenate([first, surv])
        c_all, r_all = np.concatenate([c_first, c_surv]), np.concatenate([r_first, r_surv])
        # As in `_select`: every episode whose float64 cost can be <= the k-th is re-scored.
        cand = eps[c_all - r_all <= _kth(c_all + r_all, k)]
        hits = _rescore(q, cand, vectors, offsets, params)
        log.debug(
            "pruned: %d + %d of %d episodes scanned, %d re-scored in float64",
            len(first),
            surv.size,
            finite.size,
            cand.size,
        )
        hits.sort()
        out.append(hits[:k])
    return out


def _kth(values: np.ndarray, k: int) -> float:
    """The k-th smallest finite value (inf when there are fewer)."""
    v = values[np.isfinite(values)]
    return float(np.partition(v, k - 1)[k - 1]) if v.size >= k else np.inf


def _fast_costs(
    q: np.ndarray,
    eps: np.ndarray,
    vectors: np.ndarray,
    offsets: np.ndarray,
    params: SDTWParams,
    options: EngineOptions,
) -> tuple[np.ndarray, np.ndarray]:
    """Float32-path costs of some episodes and their error radii (inf where no match)."""
    if not eps.size:
        return np.empty(0), np.empty(0)
    c, y_max, low = _scan_subset(q, eps, vectors, offsets, params, options)
    r = np.full(len(eps), np.inf)
    ok = np.isfinite(c)
    if ok.any():
        lengths = np.diff(offsets)[eps[ok]]
        r[ok] = error_radius(
            q, y_max[ok], _path_len(params, len(q), lengths), c[ok], params, low[ok]
        )
    return c, r


def _scan_subset(
    q: np.ndarray,
    eps: np.ndarray,
    vectors: np.ndarray,
    offsets: np.ndarray,
    params: SDTWParams,
    options: EngineOptions,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`_scan` of one query over some episodes, gathered in chunks of at most one block."""
    lengths = np.diff(offsets)[eps]
    max_rows = max(1, options.block_bytes // (4 * max(vectors.shape[1], len(q))))
    costs = np.empty(len(eps))
    y_max = np.empty(len(eps))
    low = np.empty(len(eps))
    lo = 0
    while lo < len(eps):
        hi = lo + 1
        rows = int(lengths[lo])
        while hi < len(eps) and rows + lengths[hi] <= max_rows:
            rows += int(lengths[hi])
            hi += 1
        chunk = eps[lo:hi]
        sub = np.concatenate(
            [read_rows(vectors, int(offsets[e]), int(offsets[e + 1])) for e in chunk]
        )
        sub_off = np.concatenate([[0], np.cumsum(lengths[lo:hi])]).astype(np.int64)
        # a small product runs faster on one BLAS thread
        ctx = single_threaded_blas() if rows < 20000 else contextlib.nullcontext()
        with ctx:
            c, ym, lw = _scan([q], sub, sub_off, params, options)
        costs[lo:hi] = c[0]
        y_max[lo:hi] = ym
        low[lo:hi] = lw[0]
        lo = hi
    return costs, y_max, low


def _scan(
    qs: list[np.ndarray],
    vectors: np.ndarray,
    offsets: np.ndarray,
    params: SDTWParams,
    options: EngineOptions,
) -> tuple[np.ndarray, np.ndarray]:
    """Float32-path cost of every query against every episode ([Q, E], inf: no match),
    each episode's largest embedding norm ([E]) and each pair's smallest computed squared
    frame distance ([Q, E]; both for the error radius)."""
    x = np.concatenate(qs, axis=0)
    seg_hi = np.cumsum([len(q) for q in qs]).astype(np.int64)
    seg_lo = np.concatenate([[0], seg_hi[:-1]]).astype(np.int64)
    xx = _sqnorms_small(x).astype(np.float32)
    n_ep = len(offsets) - 1
    costs = np.full((len(qs), n_ep), np.inf)
    low = np.zeros((len(qs), n_ep))
    y_max = np.zeros(n_ep)
    row_bytes = max(vectors.shape[1], len(x)) * 4
    blocks = episode_blocks(offsets, max(1, options.block_bytes // row_bytes))

    def rows(e0: int, e1: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        r0, r1, ep_lo, ep_hi = block_columns(offsets, e0, e1)
        return read_rows(vectors, r0, r1), ep_lo, ep_hi

    def on_cpu(e0: int, e1: int, k: kernels.Kernels) -> tuple[np.ndarray, ...]:
        y, ep_lo, ep_hi = rows(e0, e1)
        yy = k.sqnorms(y)
        g = x @ y.T
        c, lo = k.block_sdtw(
            g,
            xx,
            yy.astype(np.float32),
            seg_lo,
            seg_hi,
            ep_lo,
            ep_hi,
            params.pattern_id,
            params.squared,
        )
        return c, lo, yy, episode_norm_max(yy, ep_lo, ep_hi)

    if options.backend == "torch":
        runner = _TorchRunner(x, options.device)

        def on_device(e0: int, e1: int) -> tuple[np.ndarray, ...]:
            y, ep_lo, ep_hi = rows(e0, e1)
            c, lo, yy = runner.block(y, seg_lo, seg_hi, ep_lo, ep_hi, params)
            return c, lo, yy, episode_norm_max(yy, ep_lo, ep_hi)

        done = (
            ((e0, e1), on_device(e0, e1))
            for e0, e1 in track(
                blocks, desc="S-DTW", unit="block", disable=not options.progress, leave=False
            )
        )
    else:
        done = map_blocks(on_cpu, blocks, desc="S-DTW", progress=options.progress)
    for (e0, e1), (c, lo, yy, ym) in done:
        _check_block(yy, offsets, int(offsets[e0]))
        y_max[e0:e1] = ym
        costs[:, e0:e1] = c
        low[:, e0:e1] = lo
    return costs, y_max, low


def _sqnorms_small(x: np.ndarray) -> np.ndarray:
    # numpy for the (small) query rows: a parallel kernel launch costs more than the sum.
    x64 = np.asarray(x, dtype=np.float64)
    return np.einsum("ij,ij->i", x64, x64)


def _check_block(yy: np.ndarray, offsets: np.ndarray, r0: int) -> None:
    """A NaN or inf anywhere in a row makes its float64 squared norm non-finite."""
    bad = np.flatnonzero(~np.isfinite(yy))
    if bad.size:
        ep = int(np.searchsorted(offsets, r0 + int(bad[0]), side="right")) - 1
        raise NonFiniteVectors(f"prior embeddings: NaN or infinite values in episode {ep}", "prior")


def error_radius(
    q: np.ndarray,
    y_norm_max: np.ndarray,
    path_len: np.ndarray,
    approx: np.ndarray,
    params: SDTWParams,
    low: np.ndarray | None = None,
) -> np.ndarray:
    """Bound on |float32-path cost − float64 reference cost|, per episode.

    Squared distance: the float32 cross-term is off by at most γ_D·‖x‖‖y‖ (the standard
    dot-product bound, any summation order); rounding the norms and the two float32 sums
    adds at most 4u(‖x‖ + ‖y‖)²: δ in total. A Euclidean frame cost is then off by at most
    min(√δ, δ / (√a + √(a − δ))) for a computed squared distance a (|√a − √b| ≤ √|a − b|,
    and = |a − b| / (√a + √b)), which only shrinks as a grows: `low`, the pair's smallest
    computed a, bounds every cell (None: the √δ bound alone); plus u·(‖x‖ + ‖y‖) for the
    float32 root; the reference's own float64 cost matrix adds the same terms with
    float64's u. Both optimal paths have path_len cells, and the float32 sums along a
    path add γ_L·(cost + body).
    """
    d = q.shape[1]
    x_norm = float(np.sqrt(_sqnorms_small(q).max()))
    xy = x_norm * y_norm_max
    s1 = x_norm + y_norm_max
    delta32 = 2.0 * _gamma(d + 2, _U32) * xy + 4.0 * _U32 * s1**2
    delta64 = 2.0 * _gamma(d + 2, _U64) * xy + 4.0 * _U64 * s1**2
    if params.squared:
        cell = delta32 + delta64
    else:
        e32, e64 = np.sqrt(delta32), np.sqrt(delta64)
        if low is not None:
            a = np.asarray(low, dtype=np.float64)
            b_lo = np.maximum(a - delta32, 0.0)  # the exact squared distance is >= this
            e32 = np.minimum(e32, _ratio(delta32, np.sqrt(a) + np.sqrt(b_lo)))
            b64 = np.maximum(b_lo - delta64, 0.0)
            e64 = np.minimum(e64, _ratio(delta64, np.sqrt(b_lo) + np.sqrt(b64)))
        cell = e32 + e64 + 2.0 * _U32 * s1
    body = path_len * cell
    gl = np.array([_gamma(int(n) + 2, _U32) for n in np.atleast_1d(path_len)])
    return body + 2.0 * gl.reshape(np.shape(path_len)) * (np.abs(approx) + body) + 1e-30


def _ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    """num / den, inf where den is 0 (there the √δ bound applies)."""
    num, den = np.broadcast_arrays(np.asarray(num, dtype=np.float64), den)
    out = np.full(num.shape, np.inf)
    np.divide(num, den, out=out, where=den > 0)
    return out


def _select(
    q: np.ndarray,
    costs: np.ndarray,
    y_max_all: np.ndarray,
    low: np.ndarray,
    vectors: np.ndarray,
    offsets: np.ndarray,
    k: int,
    params: SDTWParams,
    exact: bool,
) -> list[Hit]:
    finite = np.flatnonzero(np.isfinite(costs))
    if k <= 0 or finite.size == 0:
        return []
    if not exact:
        cand = finite[np.lexsort((finite, costs[finite]))[:k]]
    else:
        lengths = np.diff(offsets)[finite]
        n = len(q)
        path_len = np.full(finite.size, n) if params.pattern == "strap" else n + lengths - 1
        radius = error_radius(q, y_max_all[finite], path_len, costs[finite], params, low[finite])
        lo, hi = costs[finite] - radius, costs[finite] + radius
        if finite.size > k:
            tau = np.partition(hi, k - 1)[k - 1]
            cand = finite[lo <= tau]
        else:
            cand = finite
        log.debug("re-ranking %d of %d episodes in float64", cand.size, finite.size)
    hits = _rescore(q, cand, vectors, offsets, params)
    hits.sort()
    return hits[:k]


class _TorchRunner:
    """The GEMM (and, for the strap pattern, the recurrence) on a torch device."""

    def __init__(self, x: np.ndarray, device: str) -> None:
        import torch

        from collage.devices import HostStaging, require_device

        require_device(device, "S-DTW device")
        try:
            self.dev = torch.device(device)
            self.x = torch.from_numpy(x).to(self.dev)
        except (RuntimeError, AssertionError) as err:
            raise UserError(f"device: cannot use torch device {device!r} ({err})") from err
        self.device = device
        self.torch = torch
        self.xx = self.x.double().pow(2).sum(1).float()
        # Prior blocks through one pinned buffer; each block's norms are read back (a
        # blocking copy) before the next block refills it.
        self._staging = HostStaging(device)

    def block(
        self,
        y: np.ndarray,
        seg_lo: np.ndarray,
        seg_hi: np.ndarray,
        ep_lo: np.ndarray,
        ep_hi: np.ndarray,
        params: SDTWParams,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Costs and lows of the block ([S, E] each) and its rows' float64 squared norms."""
        from collage.devices import ieee_fp32

        yt = self._staging(y)
        with ieee_fp32(self.device):  # no TF32: the error bound assumes float32 products
            g = self.x @ yt.T
        yy = yt.double().pow(2).sum(1)
        yy_np = yy.cpu().numpy()
        if params.pattern != "strap":
            # The horizontal step is a sequential scan along each row: run it on the CPU.
            c, low = kernels.block_sdtw(
                g.cpu().numpy(),
                self.xx.cpu().numpy(),
                yy_np.astype(np.float32),
                seg_lo,
                seg_hi,
                ep_lo,
                ep_hi,
                params.pattern_id,
                params.squared,
            )
        else:
            c, low = self._strap(g, yy.float(), seg_lo, seg_hi, ep_lo, ep_hi, params.squared)
        return c, low, yy_np

    def _strap(self, g, yy, seg_lo, seg_hi, ep_lo, ep_hi, squared):  # type: ignore[no-untyped-def]
        """Row-by-row recurrence, vectorised over every column of every episode."""
        torch = self.torch
        dev = self.dev
        b = g.shape[1]
        n_ep = len(ep_lo)
        lengths = torch.from_numpy(ep_hi - ep_lo).to(dev)
        ep_of = torch.repeat_interleave(torch.arange(n_ep, device=dev), lengths)
        pos = torch.arange(b, device=dev) - torch.from_numpy(ep_lo).to(dev)[ep_of]
        inf = torch.tensor(float("inf"), dtype=torch.float32, device=dev)
        ok1, ok2 = pos >= 1, pos >= 2
        cost = np.full((len(seg_lo), n_ep), np.inf, dtype=np.float32)
        low = np.full((len(seg_lo), n_ep), np.inf, dtype=np.float32)

        def sq(r: int) -> object:
            return (self.xx[r] + yy - 2.0 * g[r]).clamp_min(0.0)

        for si in range(len(seg_lo)):
            r0, r1 = int(seg_lo[si]), int(seg_hi[si])
            v = sq(r0)
            lo = v
            d = v if squared else v.sqrt()
            for r in range(r0 + 1, r1):
                a = torch.where(ok1, torch.roll(d, 1), inf)
                bb = torch.where(ok2, torch.roll(d, 2), inf)
                v = sq(r)
                lo = torch.minimum(lo, v)  # column 0 too: a smaller low only loosens
                d = (v if squared else v.sqrt()) + torch.minimum(a, bb)
            best = torch.full((n_ep,), float("inf"), dtype=torch.float32, device=dev)
            cost[si] = best.scatter_reduce(0, ep_of, d, reduce="amin").cpu().numpy()
            low[si] = best.scatter_reduce(0, ep_of, lo, reduce="amin").cpu().numpy()
        return cost, low
