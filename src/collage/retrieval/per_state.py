"""Per-state retrieval, the BR / FR baselines: score every prior state by its distance to
the nearest target state in a learned (VAE) space and keep the closest fraction.

Each kept state becomes a one-frame `Match` [t, t + 1); materialising it pads the window
with frame_stack frames before and action_chunk after, the "t - h .. t + h - 1" windows the
COLLAGE appendix describes, so the transformer policy can train on it.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from collage.errors import UserError
from collage.features.types import FrameEmbeddings
from collage.progress import track
from collage.retrieval import kernels
from collage.retrieval.engine import check_vectors
from collage.retrieval.matches import Match

log = logging.getLogger(__name__)


def nearest_target_distance(
    prior: np.ndarray,
    target: np.ndarray,
    *,
    block_bytes: int = 128 << 20,
    progress: bool = True,
) -> np.ndarray:
    """Euclidean distance from each prior row to its nearest target row: [N_prior] float64.

    Blocked float32 GEMM over the prior (memory: about block_bytes of float64 distances);
    norms are float64 and the squared distance is clamped at 0 before the root.
    """
    t = np.ascontiguousarray(target, dtype=np.float32)
    tt = kernels.sqnorms(t)
    out = np.empty(prior.shape[0])
    block_rows = max(1, block_bytes // (8 * max(len(t), prior.shape[1])))
    starts = range(0, prior.shape[0], block_rows)
    for lo in track(starts, desc="per-state", unit="block", disable=not progress, leave=False):
        y = np.ascontiguousarray(prior[lo : lo + block_rows], dtype=np.float32)
        yy = kernels.sqnorms(y)
        if not np.isfinite(yy).all():
            raise UserError("prior embeddings: NaN or infinite values")
        d2 = (yy[:, None] + tt[None, :]) - 2.0 * (y @ t.T).astype(np.float64)
        out[lo : lo + len(y)] = np.sqrt(np.maximum(d2.min(axis=1), 0.0))
    return out


def retrieve_states(
    target: FrameEmbeddings,
    prior: FrameEmbeddings,
    *,
    fraction: float = 0.01,
    modality: str = "fr",
    prior_dataset: str = "",
    progress: bool = True,
    notes: list[str] | None = None,
) -> list[Match]:
    """The ceil(fraction · N_prior) prior states nearest to any target state (FR: 1%).

    Ties are broken by frame order. Matches are ranked by distance; target_episode is "*"
    (a state answers the whole target set) and seg_start/seg_end are -1. `notes`, when
    given, receives a line when the budget cuts through states at one distance (frame
    order, not distance, chose among them).
    """
    if not 0.0 < fraction <= 1.0:
        raise UserError(f"fraction: must be in (0, 1], got {fraction}")
    if target.vectors.shape[0] == 0:
        raise UserError("target: no target states (empty target embeddings)")
    if prior.vectors.shape[0] == 0:
        raise UserError("prior: no prior states (empty prior embeddings)")
    check_vectors("target embeddings", target.vectors, prior.dim)
    dist = nearest_target_distance(prior.vectors, target.vectors, progress=progress)
    n_keep = min(len(dist), math.ceil(fraction * len(dist)))
    order = np.lexsort((np.arange(len(dist)), dist))[:n_keep]
    ep_of = np.searchsorted(prior.offsets, order, side="right") - 1
    out: list[Match] = []
    for rank, (row, ep) in enumerate(zip(order, ep_of, strict=True)):
        t = int(row - prior.offsets[ep])
        out.append(
            Match(
                modality=modality,
                target_episode="*",
                seg_start=-1,
                seg_end=-1,
                prior_dataset=prior_dataset,
                episode_key=prior.episode_keys[int(ep)],
                episode_index=int(ep),
                start=t,
                end=t + 1,
                cost=float(dist[row]),
                rank=rank,
            )
        )
    log.info("%s: kept %d of %d prior states", modality, n_keep, len(dist))
    if notes is not None and (note := budget_cut(dist, order, n_keep)):
        notes.append(note)
    return out


def budget_cut(dist: np.ndarray, order: np.ndarray, n_keep: int) -> str | None:
    """A line when the n_keep-state budget cuts through exactly tied distances, else None."""
    if n_keep >= len(dist):
        return None
    edge = dist[order[n_keep - 1]]
    tied = int(np.count_nonzero(dist == edge))
    kept = int(np.count_nonzero(dist[order] == edge))
    if tied == kept:
        return None
    return (
        f"the budget of {n_keep} states (state_fraction) cut through {tied} states at "
        f"the same distance {float(edge):.4g}: {kept} kept, {tied - kept} left out, "
        "by frame order"
    )
