"""Exact pruning for the S-DTW top-K: a lower bound from PCA-projected embeddings.

Every S-DTW path visits every query row, so Σ_i min_j d(x_i, y_j) bounds a cost from below;
an orthonormal projection never lengthens a vector, so evaluating it on projected
embeddings (p ≪ D dimensions, p/D of the GEMM work) still bounds the true cost once the
rounding of the projection and of the fast pass is accounted for (`lower_bounds`).
Episodes whose bound exceeds a known k-th cost cannot enter the top-K and are skipped; the
rest go through the usual exact path. The top-K is unchanged; only work is saved, and only
when the projection captures most of the variance (embeddings of real and multi-task data
do; isotropic noise does not). Euclidean cost only (the bound is on distances).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from collage.retrieval import kernels
from collage.retrieval.blocks import (
    block_columns,
    episode_blocks,
    episode_norm_max,
    map_blocks,
    read_rows,
    release_pages,
)
from collage.retrieval.sdtw import SDTWParams

log = logging.getLogger(__name__)

_U32 = 2.0**-24


def _gamma(n: int, u: float) -> float:
    return n * u / (1.0 - n * u)


@dataclass(frozen=True)
class Projection:
    """basis [p, D] float32 (rows orthonormal up to `slack`); projected prior [N, p] float32;
    y_norm_max [E]: each episode's largest full-dimensional norm."""

    basis: np.ndarray
    projected: np.ndarray
    y_norm_max: np.ndarray
    slack: float

    @property
    def dims(self) -> int:
        return int(self.basis.shape[0])


def build_projection(
    vectors: np.ndarray,
    offsets: np.ndarray,
    dims: int,
    *,
    sample_rows: int = 20000,
    block_rows: int = 32768,
    progress: bool = True,
) -> Projection:
    """PCA basis from an even sample of prior rows, and the prior projected onto it."""
    n, d = vectors.shape
    dims = int(min(dims, d))
    step = max(1, n // sample_rows)
    sample = _strided_sample(vectors, step, sample_rows)
    centred = sample - sample.mean(axis=0, dtype=np.float64).astype(np.float32)
    cov = (centred.T @ centred).astype(np.float64)
    from threadpoolctl import threadpool_limits

    # One thread: threaded LAPACK spends 3-30x longer on a 768 x 768 eigh on a busy machine
    # (0.4 s single-threaded, 1.5-11 s on 2 shared threads).
    with threadpool_limits(1, user_api="blas"):
        _, vecs = np.linalg.eigh(cov)
    basis64 = vecs[:, ::-1][:, :dims].T.copy()  # [p, D], orthonormal in float64
    basis = basis64.astype(np.float32)
    # ‖B32 v‖ ≤ (1 + slack)‖v‖: float64 orthonormality error plus the float32 rounding.
    gram = basis.astype(np.float64) @ basis.astype(np.float64).T
    slack = float(np.sqrt(np.linalg.norm(gram, 2)) - 1.0) + 1e-12
    projected = np.empty((n, dims), dtype=np.float32)
    sq = np.empty(n)

    def project(lo: int, hi: int, k: kernels.Kernels) -> tuple[np.ndarray, np.ndarray]:
        y = read_rows(vectors, lo, hi)
        return y @ basis.T, k.sqnorms(y)

    rows = [(lo, min(n, lo + block_rows)) for lo in range(0, n, block_rows)]
    for (lo, hi), (yp, yy) in map_blocks(project, rows, desc="projection", progress=progress):
        projected[lo:hi] = yp
        sq[lo:hi] = yy
    bounds = np.asarray(offsets, dtype=np.int64)
    y_norm_max = episode_norm_max(sq, bounds[:-1], bounds[1:])
    return Projection(basis, projected, y_norm_max, max(slack, 0.0))


def _strided_sample(vectors: np.ndarray, step: int, rows: int, chunk: int = 1024) -> np.ndarray:
    """vectors[::step][:rows] as float32, read `chunk` rows at a time with the memory map's
    pages given back after each: a strided read maps far more than it reads (a page and
    the kernel's fault-around window per row; most of a 900k-frame prior: 2.7 GB of RSS)."""
    idx = np.arange(0, vectors.shape[0], step)[:rows]
    out = np.empty((len(idx), vectors.shape[1]), dtype=np.float32)
    for lo in range(0, len(idx), chunk):
        part = idx[lo : lo + chunk]
        out[lo : lo + len(part)] = vectors[part]
        release_pages(vectors[int(part[0]) : int(part[-1]) + 1])
    return out


_PROJECTION_FILES = ("basis.npy", "projected.npy", "y_norm_max.npy", "slack.json")


def save_projection(proj: Projection, folder: Path) -> None:
    """Write a projection into `folder` (a stage's work folder: committed as a whole)."""
    import json

    folder.mkdir(parents=True, exist_ok=True)
    np.save(folder / "basis.npy", proj.basis)
    np.save(folder / "projected.npy", proj.projected)
    np.save(folder / "y_norm_max.npy", proj.y_norm_max)
    (folder / "slack.json").write_text(json.dumps({"slack": proj.slack, "dims": proj.dims}))


def load_projection(folder: Path) -> Projection:
    """A projection `save_projection` wrote (the projected prior memory-mapped)."""
    import json

    return Projection(
        basis=np.load(folder / "basis.npy"),
        projected=np.load(folder / "projected.npy", mmap_mode="r"),
        y_norm_max=np.load(folder / "y_norm_max.npy"),
        slack=float(json.loads((folder / "slack.json").read_text())["slack"]),
    )


def lower_bounds(
    queries: list[np.ndarray],
    proj: Projection,
    offsets: np.ndarray,
    *,
    block_bytes: int = 64 << 20,
    progress: bool = True,
) -> np.ndarray:
    """Rigorous lower bounds on every query's float64 reference cost in every episode: [Q, E].

    Every path of either step pattern visits every query row, so the cost is at least
    Σ_i min_j d(x_i, y_j). It is evaluated on the projected vectors: a computed projected
    distance is off from the exact one on the computed projections by at most the fast
    pass's cell radius (float32 cross-term, norms, root), the computed projections are off
    by ≤ √p·γ_D‖v‖ each (η), and ‖B(x − y)‖ ≤ (1 + slack)‖x − y‖. Per row, the bound is
    max(0, min_j d̂ − radius − η) / (1 + slack); the sum shrinks by a float64 margin.
    """
    p = proj.dims
    d_full = proj.basis.shape[1]
    xp_all = np.concatenate(queries) @ proj.basis.T  # one product: small ones thread badly
    seg_hi = np.cumsum([len(q) for q in queries]).astype(np.int64)
    seg_lo = np.concatenate([[0], seg_hi[:-1]]).astype(np.int64)
    xp64 = xp_all.astype(np.float64)
    xx = np.einsum("ij,ij->i", xp64, xp64)
    xp_max = np.array([np.sqrt(xx[a:b].max()) for a, b in zip(seg_lo, seg_hi, strict=True)])
    xf_max = np.array(
        [
            np.sqrt(np.einsum("ij,ij->i", q.astype(np.float64), q.astype(np.float64)).max())
            for q in queries
        ]
    )
    g32, g_full = _gamma(p + 2, _U32), _gamma(d_full + 2, _U32)
    n_ep = len(offsets) - 1
    out = np.zeros((len(queries), n_ep))
    row_bytes = max(p, len(xp_all)) * 4
    xx32 = xx.astype(np.float32)

    def bound(e0: int, e1: int, k: kernels.Kernels) -> np.ndarray:
        r0, r1, ep_lo, ep_hi = block_columns(offsets, e0, e1)
        y = proj.projected[r0:r1]
        yy = k.sqnorms(y)
        yp_max = episode_norm_max(yy, ep_lo, ep_hi)
        xm, ym = xp_max[:, None], yp_max[None, :]
        s1 = xm + ym
        radius = np.sqrt(2.0 * g32 * xm * ym + 4.0 * _U32 * s1**2) + 2.0 * _U32 * s1
        eta = np.sqrt(p) * g_full * (xf_max[:, None] + proj.y_norm_max[None, e0:e1])
        g = xp_all @ y.T
        return k.block_rowmin_bound(
            g, xx32, yy.astype(np.float32), seg_lo, seg_hi, ep_lo, ep_hi, radius + eta
        )

    blocks = episode_blocks(offsets, max(1, block_bytes // row_bytes))
    for (e0, e1), raw in map_blocks(bound, blocks, desc="S-DTW bound", progress=progress):
        out[:, e0:e1] = raw
    # the reference's own float64 rounding, generously
    xf, yf = xf_max[:, None], proj.y_norm_max[None, :]
    ref = np.array([len(q) for q in queries])[:, None] * np.sqrt(
        2.0 * _gamma(d_full + 2, 2.0**-53) * xf * yf + 4.0 * 2.0**-53 * (xf + yf) ** 2
    )
    return np.maximum(out / (1.0 + proj.slack) * (1.0 - 1e-9) - ref - 1e-12, 0.0)


def supported(params: SDTWParams) -> bool:
    return params.metric == "euclidean"
