"""Random windows of the prior: the chance level a retrieval has to beat.

For every target segment, as many prior windows as S-DTW would return (K // n per segment,
at most one per prior episode) and as long as the segment (the whole episode when it is
shorter), at episodes and offsets drawn uniformly. Nothing but the prior's episode lengths
is read, so the set's precision is the prior's share of the target's task, and a weighting
that works gives it the lowest weight. The draw is seeded by the segment and the prior's
episode keys: the same inputs give the same set, and each segment its own draw.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from collage.features.types import FrameEmbeddings
from collage.hashing import stable_hash
from collage.retrieval.matches import Match, split_k
from collage.retrieval.segment import TargetSegment
from collage.retrieval.subtraj import segment_queries, shortfall_notes


def retrieve_random(
    target: FrameEmbeddings,
    segments: Sequence[TargetSegment],
    prior: FrameEmbeddings,
    *,
    modality: str,
    k: int,
    per_segment: bool = False,
    prior_dataset: str = "",
    notes: list[str] | None = None,
) -> list[Match]:
    """Random prior windows for every target segment; `k`, `per_segment` and `notes` as
    in `retrieve_subtrajectories`. A match's cost is its place in the draw."""
    segment_queries(target, segments, prior, modality)  # the same checks as S-DTW's
    k_seg = split_k(k, len(segments), per_segment=per_segment)
    lengths = np.diff(prior.offsets)
    candidates = np.flatnonzero(lengths > 0)
    prior_id = stable_hash(list(prior.episode_keys))
    out: list[Match] = []
    got = []
    for seg in segments:
        key = target.episode_keys[seg.episode]
        rng = np.random.default_rng(int(stable_hash([prior_id, key, seg.start, seg.end]), 16))
        chosen = rng.choice(candidates, size=min(k_seg, len(candidates)), replace=False)
        got.append(len(chosen))
        for rank, e in enumerate(chosen.tolist()):
            n = min(seg.end - seg.start, int(lengths[e]))
            start = int(rng.integers(0, int(lengths[e]) - n + 1))
            out.append(
                Match(
                    modality=modality,
                    target_episode=key,
                    seg_start=seg.start,
                    seg_end=seg.end,
                    prior_dataset=prior_dataset,
                    episode_key=prior.episode_keys[e],
                    episode_index=e,
                    start=start,
                    end=start + n,
                    cost=float(rank),
                    rank=rank,
                )
            )
    if notes is not None:
        notes.extend(shortfall_notes(k, k_seg, per_segment, got, len(prior)))
    return out
