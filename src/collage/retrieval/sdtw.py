"""Subsequence DTW: the per-pair float64 reference and the shared recurrence.

Both step patterns give the query (n frames) a free start and a free end inside a prior
episode (m frames):

- ``strap`` (default; what STRAP's released code runs, ``compute_accumulated_cost_matrix_
  subsequence_dtw_21``): ``D[0, j] = c(0, j)``; ``D[i, j] = c(i, j) + min(D[i-1, j-1],
  D[i-1, j-2])``. Every query frame is matched to exactly one prior frame and a match spans
  n..2n-1 prior frames, so an episode shorter than the query has no match.
- ``symmetric`` (the paper's appendix): steps (1,0), (0,1), (1,1); ``D[0, j] = c(0, j)``.
  Any episode with at least one frame matches.

The start column is carried through the recurrence instead of back-tracking, so the
returned start is exact (STRAP's back-tracking wraps to the last column at j = 1). Ties:
the (1,1) predecessor wins, then (1,2) / vertical, then horizontal; the earliest end wins.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numba as nb
import numpy as np

from collage.errors import UserError

Pattern = Literal["strap", "symmetric"]
Metric = Literal["euclidean", "sqeuclidean"]
PATTERNS: tuple[str, ...] = ("strap", "symmetric")
METRICS: tuple[str, ...] = ("euclidean", "sqeuclidean")
STRAP, SYMMETRIC = 0, 1


@dataclass(frozen=True)
class SDTWParams:
    """pattern: step pattern; metric: frame cost (Euclidean, or its square)."""

    pattern: Pattern = "strap"
    metric: Metric = "euclidean"

    def __post_init__(self) -> None:
        if self.pattern not in PATTERNS:
            raise UserError(f"pattern: expected one of {PATTERNS}, got {self.pattern!r}")
        if self.metric not in METRICS:
            raise UserError(f"metric: expected one of {METRICS}, got {self.metric!r}")

    @property
    def pattern_id(self) -> int:
        return STRAP if self.pattern == "strap" else SYMMETRIC

    @property
    def squared(self) -> bool:
        return self.metric == "sqeuclidean"


@dataclass(frozen=True)
class Alignment:
    """Best subsequence match of a query in one episode; end is exclusive."""

    cost: float
    start: int
    end: int


def cost_matrix(x: np.ndarray, y: np.ndarray, *, squared: bool = False) -> np.ndarray:
    """Frame costs [n, m] in float64, ``‖x‖² + ‖y‖² − 2x·y`` clamped at 0 before the root."""
    x64 = np.asarray(x, dtype=np.float64)
    y64 = np.asarray(y, dtype=np.float64)
    xx = np.einsum("ij,ij->i", x64, x64)
    yy = np.einsum("ij,ij->i", y64, y64)
    c = xx[:, None] + yy[None, :] - 2.0 * (x64 @ y64.T)
    np.maximum(c, 0.0, out=c)
    return c if squared else np.sqrt(c, out=c)


@nb.njit(cache=True, nogil=True)
def _row_step(
    c_row: np.ndarray,
    prev_d: np.ndarray,
    prev_s: np.ndarray,
    cur_d: np.ndarray,
    cur_s: np.ndarray,
    pattern: int,
) -> None:
    """One DP row: fill cur_d / cur_s from the previous row and this row's costs."""
    m = c_row.shape[0]
    inf = np.inf
    for j in range(m):
        a = prev_d[j - 1] if j >= 1 else inf
        best = a
        src = prev_s[j - 1] if j >= 1 else -1
        if pattern == 0:
            b = prev_d[j - 2] if j >= 2 else inf
            if b < best:
                best = b
                src = prev_s[j - 2]
        else:
            b = prev_d[j]
            if b < best:
                best = b
                src = prev_s[j]
            if j >= 1 and cur_d[j - 1] < best:
                best = cur_d[j - 1]
                src = cur_s[j - 1]
        if best < inf:
            cur_d[j] = c_row[j] + best
            cur_s[j] = src
        else:
            cur_d[j] = inf
            cur_s[j] = -1


@nb.njit(cache=True, nogil=True)  # nogil: the engine re-scores pairs on several threads
def _sdtw_on_costs(c: np.ndarray, pattern: int) -> tuple[float, int, int]:
    n, m = c.shape
    prev_d = np.empty(m)
    prev_s = np.empty(m, dtype=np.int64)
    cur_d = np.empty(m)
    cur_s = np.empty(m, dtype=np.int64)
    for j in range(m):
        prev_d[j] = c[0, j]
        prev_s[j] = j
    for i in range(1, n):
        _row_step(c[i], prev_d, prev_s, cur_d, cur_s, pattern)
        prev_d, cur_d = cur_d, prev_d
        prev_s, cur_s = cur_s, prev_s
    best = np.inf
    end = -1
    for j in range(m):
        if prev_d[j] < best:
            best = prev_d[j]
            end = j
    if end < 0:
        return np.inf, -1, -1
    return best, prev_s[end], end + 1


def sdtw_costs(c: np.ndarray, pattern: Pattern = "strap") -> Alignment | None:
    """S-DTW on a precomputed cost matrix [n, m]; None when no alignment exists."""
    c = np.ascontiguousarray(c, dtype=np.float64)
    if c.ndim != 2 or c.shape[0] == 0 or c.shape[1] == 0:
        return None
    cost, start, end = _sdtw_on_costs(c, STRAP if pattern == "strap" else SYMMETRIC)
    if not math.isfinite(cost):
        return None
    return Alignment(float(cost), int(start), int(end))


def sdtw_pair(x: np.ndarray, y: np.ndarray, params: SDTWParams | None = None) -> Alignment | None:
    """The float64 per-pair reference: best match of query x [n, D] inside episode y [m, D]."""
    params = params or SDTWParams()
    if params.pattern == "strap" and len(y) < len(x):
        return None  # a strap match spans at least n frames
    return sdtw_costs(cost_matrix(x, y, squared=params.squared), params.pattern)
