"""Numba kernels of PointNet++'s sampling and grouping on the CPU, one thread (numba's
thread pool beside torch's OpenMP threads fought for the cores: 3x slower on 2 threads).

Both reproduce the torch formulation of revision 0 (`shape_reference.py`) exactly: the
same float32 arithmetic in the same order, the same tie-breaks (the first maximum, the
first points in index order), so the sampled indices are identical; only the per-centroid
torch dispatch and the full sort are gone.
"""

from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True)
def farthest_points(xyz: np.ndarray, n: int) -> np.ndarray:
    """xyz [B, M, 3] float32 → [B, n] int64, farthest point sampling from point 0."""
    b, m, _ = xyz.shape
    out = np.empty((b, n), dtype=np.int64)
    for c in range(b):
        dist = np.full(m, np.inf, dtype=np.float32)
        cur = 0
        for i in range(n):
            out[c, i] = cur
            x0, y0, z0 = xyz[c, cur, 0], xyz[c, cur, 1], xyz[c, cur, 2]
            best = np.float32(-np.inf)
            arg = 0
            for j in range(m):
                dx = xyz[c, j, 0] - x0
                dy = xyz[c, j, 1] - y0
                dz = xyz[c, j, 2] - z0
                d = dx * dx + dy * dy + dz * dz  # torch's pow(2).sum(-1) order
                if d < dist[j]:
                    dist[j] = d
                v = dist[j]
                if v > best:  # strict: the first maximum, as torch.argmax
                    best = v
                    arg = j
            cur = arg
    return out


@nb.njit(cache=True)
def first_in_ball(far: np.ndarray, k: int) -> np.ndarray:
    """far [R, M] bool (outside the ball) → [R, k] int64: the first k inside in index
    order, padded with the first one (0 when none is inside)."""
    r, m = far.shape
    out = np.empty((r, k), dtype=np.int64)
    for row in range(r):
        got = 0
        for j in range(m):
            if not far[row, j]:
                out[row, got] = j
                got += 1
                if got == k:
                    break
        pad = out[row, 0] if got else 0
        for t in range(got, k):
            out[row, t] = pad
    return out
