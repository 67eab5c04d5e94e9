"""The random retrieval kind: prior windows drawn uniformly, the chance level."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from collage.errors import UserError
from collage.features.index import FrameIndexConfig, FrameIndexEncoder
from collage.features.types import FrameEmbeddings
from collage.retrieval.kinds import RetrievalInputs, RetrievalOptions, retrieve
from collage.retrieval.segment import TargetSegment
from features_helpers import make_episode


def _emb(lengths: list[int], name: str) -> FrameEmbeddings:
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    vectors = np.concatenate([np.arange(n, dtype=np.float32) for n in lengths])[:, None]
    keys = tuple(f"{name}{i}" for i in range(len(lengths)))
    return FrameEmbeddings(vectors, offsets, keys, "frame-index:test", "fp")


def _random(
    prior: FrameEmbeddings,
    target: FrameEmbeddings,
    segments: list[TargetSegment],
    k: int,
    notes: list[str] | None = None,
    **options: object,
) -> list:
    inputs = RetrievalInputs(
        target=target, prior=prior, prior_lengths=(), segments=segments, modality="random"
    )
    return retrieve("random", inputs, RetrievalOptions(k=k, **options), notes)  # type: ignore[arg-type]


SEGMENTS = [TargetSegment(0, 0, 25), TargetSegment(0, 25, 60), TargetSegment(1, 0, 40)]


def test_windows_are_as_many_and_as_long_as_sdtw_would_give() -> None:
    lengths = [50, 10, 80, 0, 30] * 4  # one empty episode in every five
    prior, target = _emb(lengths, "p"), _emb([60, 40], "t")
    matches = _random(prior, target, SEGMENTS, k=12)
    assert len(matches) == 12
    for seg in SEGMENTS:
        ms = [
            m
            for m in matches
            if (m.seg_start, m.seg_end) == (seg.start, seg.end)
            and m.target_episode == f"t{seg.episode}"
        ]
        assert [m.rank for m in ms] == [0, 1, 2, 3]  # 12 // 3 per segment
        assert len({m.episode_index for m in ms}) == 4  # at most one per prior episode
        for m in ms:
            n = lengths[m.episode_index]
            assert n > 0 and m.episode_key == f"p{m.episode_index}"
            assert m.length == min(seg.end - seg.start, n) and 0 <= m.start <= m.end <= n
    # per_segment counts per segment, as S-DTW's option does
    assert len(_random(prior, target, SEGMENTS, k=2, per_segment=True)) == 6


def test_the_draw_is_seeded_by_its_inputs() -> None:
    prior, target = _emb([40] * 30, "p"), _emb([60, 40], "t")
    first = _random(prior, target, SEGMENTS, k=9)
    assert first == _random(prior, target, SEGMENTS, k=9)
    # each segment its own draw; another prior another draw
    starts = {
        (m.seg_start, m.target_episode): (m.episode_index, m.start) for m in first if m.rank == 0
    }
    assert len(set(starts.values())) == 3
    other = _random(_emb([40] * 30, "q"), target, SEGMENTS, k=9)
    assert [(m.episode_index, m.start) for m in other] != [
        (m.episode_index, m.start) for m in first
    ]


def test_the_sets_precision_is_the_priors_share_of_the_task() -> None:
    # 10% of the prior's episodes are "the target's task" (the first 20 of 200); over many
    # segments the share drawn stays near it, which is what makes it the chance level.
    prior, target = _emb([30] * 200, "p"), _emb([400] * 20, "t")
    segments = [TargetSegment(e, s, s + 20) for e in range(20) for s in range(0, 400, 20)]
    matches = _random(prior, target, segments, k=10 * len(segments))
    share = sum(m.episode_index < 20 for m in matches) / len(matches)
    assert len(matches) == 4000 and 0.085 < share < 0.115
    counts = Counter(m.episode_index for m in matches)
    assert len(counts) == 200 and max(counts.values()) < 2.5 * 4000 / 200


def test_a_small_prior_gives_fewer_and_says_so() -> None:
    notes: list[str] = []
    matches = _random(_emb([30, 30], "p"), _emb([60, 40], "t"), SEGMENTS, k=15, notes=notes)
    assert len(matches) == 6  # 2 prior episodes per segment
    assert len(notes) == 1 and "6 of 15" in notes[0]


def test_it_checks_its_inputs_as_sdtw_does() -> None:
    prior, target = _emb([30], "p"), _emb([60], "t")
    with pytest.raises(UserError, match="out of range"):
        _random(prior, target, [TargetSegment(0, 50, 70)], k=1)
    with pytest.raises(UserError, match="no segments"):
        _random(prior, target, [], k=1)


def test_frame_index_vectors_are_the_frames_indices() -> None:
    enc = FrameIndexEncoder(FrameIndexConfig())
    ep = make_episode(3, t=9)
    vectors = enc.encode_episode(ep, batch_size=4)
    assert vectors.dtype == np.float32 and vectors.shape == (9, 1)
    assert vectors[:, 0].tolist() == list(range(9))
    assert enc.reads() == ("actions",)
