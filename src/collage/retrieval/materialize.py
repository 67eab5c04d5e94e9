"""Retrieved sets: matches turned into training episodes with provenance.

Each match [start, end) becomes the frames start - frame_stack .. end + action_chunk - 1 of
its prior episode, indices clamped to the episode so edge frames repeat (STRAP pads the
same way for frame stacking and action chunking). Provenance keeps the source file
(absolute), the prior episode key, its task, the unpadded [start, end) and the prior
episode's content fingerprint; attrs keep the match itself: the prior dataset's episode
key and frame range (prior_episode, prior_start, prior_end: the prior's embedding-store
rows, which the provenance need not name when the prior's episodes carry provenance of
their own) and the padding (pad_before, pad_after). Rewards and dones are the prior's at
the window's frames where it has them (else the writer's zeros and final 1).
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from collage.data.episode import (
    Camera,
    Dataset,
    Episode,
    LazyArray,
    Provenance,
    episode_fingerprint,
)
from collage.errors import UserError
from collage.retrieval.matches import Match


def window_indices(
    start: int, end: int, length: int, frame_stack: int, action_chunk: int
) -> np.ndarray:
    """Frame indices of a padded window, edges repeated: [frame_stack + (end-start) + chunk]."""
    idx = np.arange(start - frame_stack, end + action_chunk)
    return np.clip(idx, 0, length - 1)


def _take(stream: Any, idx: np.ndarray) -> np.ndarray:
    # Readers accept sorted unique indices; repeat the edge frames after loading.
    uniq, inverse = np.unique(idx, return_inverse=True)
    if isinstance(stream, LazyArray):
        return stream[uniq][inverse]
    return np.asarray(stream)[uniq][inverse]


def _slice_camera(cam: Camera, idx: np.ndarray) -> Camera:
    return Camera(
        rgb=None if cam.rgb is None else _take(cam.rgb, idx),
        depth=None if cam.depth is None else _take(cam.depth, idx),
        segmentation=None if cam.segmentation is None else _take(cam.segmentation, idx),
        intrinsics=cam.intrinsics,
        extrinsics=cam.extrinsics,
    )


def window_episode(
    ep: Episode, match: Match, frame_stack: int, action_chunk: int, source: str
) -> Episode:
    """One match as an episode of its padded window."""
    t = len(ep)
    if not 0 <= match.start < match.end <= t:
        raise UserError(
            f"match {match.episode_key}[{match.start}:{match.end}]: outside the prior episode"
            f" of {t} frames (was the matches table made for another dataset?)"
        )
    idx = window_indices(match.start, match.end, t, frame_stack, action_chunk)
    prov = ep.provenance
    source = prov.source if prov and prov.source else source
    if source and os.path.exists(source):
        source = os.path.abspath(source)
    fingerprint = prov.fingerprint if prov and prov.fingerprint else episode_fingerprint(ep)
    return Episode(
        key=f"{match.modality}/{match.episode_key}/{match.start}-{match.end}",
        instruction=ep.instruction,
        actions=_take(ep.actions, idx),
        ee_pos=_take(ep.ee_pos, idx),
        low_dim={k: _take(v, idx) for k, v in ep.low_dim.items()},
        cameras={k: _slice_camera(c, idx) for k, c in ep.cameras.items()},
        provenance=Provenance(
            source=source,
            episode_key=prov.episode_key if prov else ep.key,
            task=ep.task,
            start=(prov.start if prov else 0) + match.start,
            end=(prov.start if prov else 0) + match.end,
            fingerprint=fingerprint,
        ),
        attrs={
            "modality": match.modality,
            "target_episode": match.target_episode,
            "seg_start": match.seg_start,
            "seg_end": match.seg_end,
            "cost": match.cost,
            "rank": match.rank,
            "pad_before": frame_stack,
            "pad_after": action_chunk,
            "prior_episode": match.episode_key,
            "prior_start": match.start,
            "prior_end": match.end,
        },
        rewards=None if ep.rewards is None else _take(ep.rewards, idx),
        dones=None if ep.dones is None else _take(ep.dones, idx),
    )


def iter_windows(
    matches: Sequence[Match], prior: Dataset, *, frame_stack: int, action_chunk: int
) -> Iterator[Episode]:
    """Episodes for `matches`, in order; prior episodes are found by key."""
    if frame_stack < 0 or action_chunk < 0:
        raise UserError("frame_stack and action_chunk must be >= 0")
    index: dict[str, int] = {}
    for i in range(len(prior)):
        index.setdefault(prior[i].key, i)
    for m in matches:
        if m.episode_key not in index:
            raise UserError(
                f"{prior.path or 'prior'}: no episode {m.episode_key!r} (matches "
                "table made for another dataset?)"
            )
        yield window_episode(prior[index[m.episode_key]], m, frame_stack, action_chunk, prior.path)


def write_retrieved_set(
    path: str | os.PathLike[str],
    matches: Sequence[Match],
    prior: Dataset,
    *,
    frame_stack: int,
    action_chunk: int,
    overwrite: bool = False,
    env_meta: dict[str, Any] | None = None,
) -> Path:
    """Materialise matches as a robomimic HDF5 retrieved set (through `write_robomimic`)."""
    from collage.data import write_robomimic

    if not matches:
        raise UserError(f"{path}: no matches to write")
    episodes = iter_windows(matches, prior, frame_stack=frame_stack, action_chunk=action_chunk)
    return write_robomimic(path, episodes, overwrite=overwrite, env_meta=env_meta)
