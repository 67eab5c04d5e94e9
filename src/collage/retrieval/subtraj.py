"""Sub-trajectory retrieval for one modality: target segments → S-DTW top-k → `Match`es."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from collage.errors import UserError
from collage.features.types import FrameEmbeddings
from collage.retrieval.engine import EngineOptions, search
from collage.retrieval.matches import Match, split_k
from collage.retrieval.prune import Projection
from collage.retrieval.sdtw import SDTWParams
from collage.retrieval.segment import TargetSegment


def retrieve_subtrajectories(
    target: FrameEmbeddings,
    segments: Sequence[TargetSegment],
    prior: FrameEmbeddings,
    *,
    modality: str,
    k: int,
    per_segment: bool = False,
    prior_dataset: str = "",
    episode_base: int = 0,
    params: SDTWParams | None = None,
    options: EngineOptions | None = None,
    notes: list[str] | None = None,
    projection: Projection | None = None,
) -> list[Match]:
    """Top matches of every target segment in the prior (`projection`: a prebuilt
    `prune.Projection` of it, for exact pruning).

    k is the modality's total, split as k // len(segments) per segment (STRAP), or, with
    per_segment, the count per segment. episode_base offsets the prior's episode indices
    (a shard of a larger prior), so shard results merge with `merge_shards`. `notes`, when
    given, receives a line when fewer than k matches came back, or k was below the number
    of segments.
    """
    queries = segment_queries(target, segments, prior, modality)
    k_seg = split_k(k, len(segments), per_segment=per_segment)
    hits = search(queries, prior.vectors, prior.offsets, k_seg, params, options, projection)
    if notes is not None:
        notes.extend(shortfall_notes(k, k_seg, per_segment, [len(h) for h in hits], len(prior)))
    out: list[Match] = []
    for seg, seg_hits in zip(segments, hits, strict=True):
        for rank, h in enumerate(seg_hits):
            out.append(
                Match(
                    modality=modality,
                    target_episode=target.episode_keys[seg.episode],
                    seg_start=seg.start,
                    seg_end=seg.end,
                    prior_dataset=prior_dataset,
                    episode_key=prior.episode_keys[h.episode],
                    episode_index=h.episode + episode_base,
                    start=h.start,
                    end=h.end,
                    cost=h.cost,
                    rank=rank,
                )
            )
    return out


def segment_queries(
    target: FrameEmbeddings,
    segments: Sequence[TargetSegment],
    prior: FrameEmbeddings,
    modality: str,
) -> list[np.ndarray]:
    """Each target segment's frames, after checking that target, prior and segments can
    be matched frame by frame (one line for what cannot)."""
    if len(target) == 0 or target.vectors.shape[0] == 0:
        raise UserError("target: no target episodes (empty target embeddings)")
    if len(prior) == 0:
        raise UserError("prior: no prior episodes (empty prior embeddings)")
    if target.per_episode or prior.per_episode:
        raise UserError(f"{modality}: per-episode embeddings cannot be matched frame by frame")
    if target.dim != prior.dim:
        raise UserError(
            f"{modality}: target embedding dimension {target.dim} does not match the prior's"
            f" {prior.dim} (target {target.encoder_id!r}, prior {prior.encoder_id!r})"
        )
    if not segments:
        raise UserError("target: no segments to retrieve for")
    queries = []
    for seg in segments:
        ep = target.episode(seg.episode)
        if not 0 <= seg.start < seg.end <= len(ep):
            raise UserError(f"target segment {seg}: out of range for episode of {len(ep)} frames")
        queries.append(ep[seg.start : seg.end])
    return queries


def shortfall_notes(
    k: int, k_seg: int, per_segment: bool, got: Sequence[int], n_prior: int
) -> list[str]:
    """Lines for a retrieval that returned other than K matches."""
    out = []
    if not per_segment and k < len(got):
        out.append(
            f"k={k} is smaller than the {len(got)} target segments: 1 match per "
            f"segment, {len(got)} in all"
        )
    short = [n for n in got if n < k_seg]
    if short:
        out.append(
            f"retrieved {sum(got)} of {k_seg * len(got)} sub-trajectories ({k_seg} per "
            f"segment x {len(got)} segments): {len(short)} segment(s) got fewer (at most one "
            f"match per prior episode; the prior has {n_prior})"
        )
    return out
