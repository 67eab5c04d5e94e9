"""Velocity segmentation of target demonstrations into sub-trajectories (STRAP's heuristic).

Matches STRAP's released code (``segment_trajectory_by_derivative`` and
``merge_short_segments`` in ``strap/utils/retrieval_utils.py``): velocity at step t is
``sum(|ee[t + 1] - ee[t]|)`` over x, y, z; every step below ``epsilon`` is a pause that ends the
current segment *after* frame t; segments shorter than ``min_length`` are merged into the next
one, and a short last segment into the previous one. Segments cover every frame exactly once.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Annotated

import numpy as np
from pydantic import Field

from collage.errors import UserError
from collage.settings import COUNT_MAX, settings

EPS_SIM = 5e-3
EPS_REAL = 2e-3


@settings
@dataclass(frozen=True)
class SegmentParams:
    """How target demonstrations split: the experiment config's `[segment]` table, the
    segment stage's fields and `collage segment`'s and `collage retrieve`'s flags (all
    generated from these fields; their descriptions are the flags' help)."""

    epsilon: Annotated[
        float,
        Field(
            gt=0.0,
            description="Pause threshold on the L1 end-effector velocity (real robot: 2e-3).",
        ),
    ] = EPS_SIM
    min_length: Annotated[
        int,
        Field(ge=1, le=COUNT_MAX, description="Segments shorter than this merge into the next."),
    ] = 20


@dataclass(frozen=True)
class TargetSegment:
    """Frames [start, end) of target episode `episode` (its index in the target set)."""

    episode: int
    start: int
    end: int


def velocity(ee_pos: np.ndarray) -> np.ndarray:
    """L1 norm of the frame-to-frame xyz difference: [T - 1]."""
    pos = np.asarray(ee_pos, dtype=np.float64)
    if pos.ndim != 2 or pos.shape[1] < 3:
        raise UserError(f"ee_pos: expected shape [T, 3], got {tuple(pos.shape)}")
    return np.abs(np.diff(pos[:, :3], axis=0)).sum(axis=1)


def segment_bounds(
    ee_pos: np.ndarray, params: SegmentParams | None = None
) -> list[tuple[int, int]]:
    """Split one episode into [start, end) frame ranges that cover it in order."""
    params = params or SegmentParams()
    pos = np.asarray(ee_pos)
    if len(pos) == 0:
        raise UserError("ee_pos: empty episode cannot be segmented")
    if not np.all(np.isfinite(pos[:, :3])):
        raise UserError("ee_pos: contains NaN or infinite values")
    vel = velocity(pos)
    # A pause at step t (between frames t and t + 1) closes the segment after frame t.
    cuts = [int(t) + 1 for t in np.flatnonzero(vel < params.epsilon)]
    edges = [0, *cuts]
    if edges[-1] < len(pos):
        edges.append(len(pos))
    raw = list(itertools.pairwise(edges))
    return _merge_short(raw, params.min_length)


def _merge_short(raw: list[tuple[int, int]], min_length: int) -> list[tuple[int, int]]:
    merged: list[tuple[int, int]] = []
    cur_s, cur_e = raw[0]
    for s, e in raw[1:]:
        if cur_e - cur_s < min_length:
            cur_e = e  # too short: absorb the next segment
        else:
            merged.append((cur_s, cur_e))
            cur_s, cur_e = s, e
    if cur_e - cur_s < min_length and merged:
        merged[-1] = (merged[-1][0], cur_e)  # short tail joins the previous segment
    else:
        # STRAP indexes merged[-1] here and fails on an episode shorter than min_length;
        # such an episode is kept whole as one segment instead.
        merged.append((cur_s, cur_e))
    return merged


def segment_episodes(
    ee_positions: Sequence[np.ndarray], params: SegmentParams | None = None
) -> list[TargetSegment]:
    """Segments of every episode, in episode order (ee_positions[i] is episode i's [T, 3])."""
    out: list[TargetSegment] = []
    for i, ee in enumerate(ee_positions):
        try:
            bounds = segment_bounds(ee, params)
        except UserError as err:
            raise UserError(f"target episode {i}: {err}") from err
        out.extend(TargetSegment(i, s, e) for s, e in bounds)
    return out
