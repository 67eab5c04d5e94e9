"""Velocity segmentation (STRAP's heuristic and merge rule)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from collage.errors import UserError
from collage.retrieval.segment import SegmentParams, segment_bounds, velocity
from collage.settings import validate


def _path(moves: list[float]) -> np.ndarray:
    """ee positions whose step t moves |moves[t]| along x (velocity = moves[t])."""
    x = np.concatenate([[0.0], np.cumsum(moves)])
    return np.stack([x, np.zeros_like(x), np.zeros_like(x)], axis=1).astype(np.float32)


def test_velocity_is_l1_of_xyz_steps() -> None:
    ee = np.array([[0, 0, 0, 9], [1, -2, 0.5, 9], [1, -2, 0.5, 0]], dtype=np.float32)
    np.testing.assert_allclose(velocity(ee), [3.5, 0.0])


def test_cuts_after_each_pause() -> None:
    # steps 0..4 move, step 5 pauses, 6..9 move, step 10 pauses, 11..12 move: 14 frames.
    moves = [0.1] * 5 + [0.0] + [0.1] * 4 + [0.0] + [0.1] * 2
    bounds = segment_bounds(_path(moves), SegmentParams(epsilon=5e-3, min_length=1))
    # the pause at step t closes the segment after frame t (STRAP: states[start:stop + 1])
    assert bounds == [(0, 6), (6, 11), (11, 14)]


def test_short_segments_merge_into_next_and_tail_into_previous() -> None:
    moves = [0.1] * 2 + [0.0] + [0.1] * 6 + [0.0] + [0.1] * 2
    # raw: (0,3) (3,10) (10,13); min_len 5: (0,3) absorbs (3,10); the short tail joins it
    bounds = segment_bounds(_path(moves), SegmentParams(epsilon=5e-3, min_length=5))
    assert bounds == [(0, 13)]
    moves = [0.1] * 2 + [0.0] + [0.1] * 6 + [0.0] + [0.1] * 8
    assert segment_bounds(_path(moves), SegmentParams(min_length=5)) == [(0, 10), (10, 19)]


def test_consecutive_pauses_and_real_threshold() -> None:
    moves = [0.01] * 25 + [0.001, 0.001, 0.001] + [0.01] * 25
    sim = segment_bounds(_path(moves), SegmentParams(epsilon=5e-3, min_length=20))
    real = segment_bounds(_path(moves), SegmentParams(epsilon=2e-3, min_length=20))
    assert sim == real
    assert sim[0] == (0, 26) and sim[-1][1] == 54
    # a slow 0.003-step is a pause in simulation (5e-3) but not on the real robot (2e-3)
    moves = [0.01] * 25 + [0.003] + [0.01] * 25
    assert segment_bounds(_path(moves), SegmentParams(epsilon=5e-3)) == [(0, 26), (26, 52)]
    assert segment_bounds(_path(moves), SegmentParams(epsilon=2e-3)) == [(0, 52)]


def test_segments_cover_every_frame() -> None:
    rng = np.random.default_rng(0)
    moves = np.where(rng.random(300) < 0.1, 0.0, 0.02)
    bounds = segment_bounds(_path(list(moves)))
    assert bounds[0][0] == 0 and bounds[-1][1] == 301
    assert all(a[1] == b[0] for a, b in itertools.pairwise(bounds))
    assert all(e - s >= 20 for s, e in bounds)


def test_episode_shorter_than_min_len_is_one_segment() -> None:
    assert segment_bounds(_path([0.1, 0.0, 0.1])) == [(0, 4)]
    assert segment_bounds(np.zeros((1, 3))) == [(0, 1)]


def test_bad_input() -> None:
    with pytest.raises(UserError, match="empty"):
        segment_bounds(np.zeros((0, 3)))
    with pytest.raises(UserError, match=r"\[T, 3\]"):
        segment_bounds(np.zeros((5, 2)))
    with pytest.raises(UserError, match="NaN"):
        segment_bounds(np.array([[0, 0, 0], [np.nan, 0, 0]]))
    with pytest.raises(UserError, match=r"segment.min_length: must be >= 1, got 0"):
        validate(SegmentParams, {"min_length": 0}, "segment")
    with pytest.raises(UserError, match=r"segment.epsilon: must be a finite number"):
        validate(SegmentParams, {"epsilon": float("inf")}, "segment")
