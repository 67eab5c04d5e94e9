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

`Frames` says which camera frames a set stores. Every camera (the default, what
`collage retrieve` writes) makes a set anyone can train on; an experiment's retrieve stage
stores only the RGB of the cameras its policies read, at the size they read, because a
window copied at full resolution costs gigabytes a low-dim policy never loads. Such a
lean set's episodes say so in their attrs (frames_cameras, frames_size), and
`restore_frames` gives one back every camera of its prior window (the mixture export).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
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

LEAN_CAMERAS = "frames_cameras"  # episode attrs of a lean set: its cameras, comma-joined
LEAN_SIZE = "frames_size"  # and their size (0: the prior's own)


@dataclass(frozen=True)
class Frames:
    """The camera frames a retrieved set stores.

    cameras None: every camera of the prior, every stream, at the prior's resolution. A
    tuple: only those cameras' RGB, resized to `size` x `size` (0: the prior's size) the
    way the policy resizes them when it loads a dataset (so it reads the same pixels).
    """

    cameras: tuple[str, ...] | None = None
    size: int = 0

    @property
    def full(self) -> bool:
        return self.cameras is None

    def describe(self) -> str:
        if self.cameras is None:
            return "every camera at the prior's resolution"
        if not self.cameras:
            return "no camera frames"
        size = f"{self.size}x{self.size}" if self.size else "the prior's resolution"
        return f"RGB of {', '.join(self.cameras)} at {size}"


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


def _lean_camera(ep: Episode, name: str, idx: np.ndarray, size: int) -> Camera:
    from collage.data.frames import resize_frames  # the policy's own resize: same pixels

    cam = ep.cameras.get(name)
    if cam is None or cam.rgb is None:
        raise UserError(
            f"prior episode {ep.key!r} has no RGB camera {name!r}, which the policy reads "
            f"(has: {', '.join(sorted(ep.cameras)) or 'none'})"
        )
    return Camera(rgb=resize_frames(_take(cam.rgb, idx), size))


def _window_cameras(ep: Episode, idx: np.ndarray, frames: Frames) -> dict[str, Camera]:
    if frames.cameras is None:
        return {k: _slice_camera(c, idx) for k, c in ep.cameras.items()}
    return {c: _lean_camera(ep, c, idx, frames.size) for c in frames.cameras}


def _lean_attrs(frames: Frames) -> dict[str, Any]:
    # Absent from full sets, whose bytes (and retrieve keys) stay what they were.
    if frames.cameras is None:
        return {}
    return {LEAN_CAMERAS: ",".join(frames.cameras), LEAN_SIZE: frames.size}


def window_episode(
    ep: Episode,
    match: Match,
    frame_stack: int,
    action_chunk: int,
    source: str,
    frames: Frames = Frames(),
) -> Episode:
    """One match as an episode of its padded window, with the camera frames `frames` names."""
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
        cameras=_window_cameras(ep, idx, frames),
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
            **_lean_attrs(frames),
        },
        rewards=None if ep.rewards is None else _take(ep.rewards, idx),
        dones=None if ep.dones is None else _take(ep.dones, idx),
    )


def _key_index(prior: Dataset) -> dict[str, int]:
    index: dict[str, int] = {}
    for i in range(len(prior)):
        index.setdefault(prior[i].key, i)
    return index


def iter_windows(
    matches: Sequence[Match],
    prior: Dataset,
    *,
    frame_stack: int,
    action_chunk: int,
    frames: Frames = Frames(),
) -> Iterator[Episode]:
    """Episodes for `matches`, in order; prior episodes are found by key."""
    if frame_stack < 0 or action_chunk < 0:
        raise UserError("frame_stack and action_chunk must be >= 0")
    index = _key_index(prior)
    for m in matches:
        if m.episode_key not in index:
            raise UserError(
                f"{prior.path or 'prior'}: no episode {m.episode_key!r} (matches "
                "table made for another dataset?)"
            )
        pep = prior[index[m.episode_key]]
        yield window_episode(pep, m, frame_stack, action_chunk, prior.path, frames)


def write_retrieved_set(
    path: str | os.PathLike[str],
    matches: Sequence[Match],
    prior: Dataset,
    *,
    frame_stack: int,
    action_chunk: int,
    overwrite: bool = False,
    env_meta: dict[str, Any] | None = None,
    frames: Frames = Frames(),
) -> Path:
    """Materialise matches as a robomimic HDF5 retrieved set (through `write_robomimic`)."""
    from collage.data import write_robomimic

    if not matches:
        raise UserError(f"{path}: no matches to write")
    episodes = iter_windows(
        matches, prior, frame_stack=frame_stack, action_chunk=action_chunk, frames=frames
    )
    return write_robomimic(path, episodes, overwrite=overwrite, env_meta=env_meta)


def is_lean(ep: Episode) -> bool:
    """Whether `ep` is a window of a set that stored only some camera frames."""
    return LEAN_CAMERAS in ep.attrs


class PriorFrames:
    """Gives a lean set's windows back every camera of the prior (as a full set stores
    them): the prior's episodes are found by the key the window's attrs name."""

    def __init__(self, prior: Dataset) -> None:
        self.prior = prior
        self._index: Mapping[str, int] | None = None

    def restore(self, ep: Episode) -> Episode:
        """`ep` with its cameras read from the prior; `ep` itself if it is not lean."""
        if not is_lean(ep):
            return ep
        if self._index is None:
            self._index = _key_index(self.prior)
        a = ep.attrs
        key = str(a.get("prior_episode", ""))
        if key not in self._index:
            raise UserError(
                f"{self.prior.path or 'prior'}: no episode {key!r}, which retrieved window "
                f"{ep.key!r} came from (is this the prior the set was retrieved from?)"
            )
        pep = self.prior[self._index[key]]
        idx = window_indices(
            int(a["prior_start"]),
            int(a["prior_end"]),
            len(pep),
            int(a["pad_before"]),
            int(a["pad_after"]),
        )
        if len(idx) != len(ep):
            raise UserError(
                f"retrieved window {ep.key!r}: {len(ep)} frames, but its attrs name "
                f"{len(idx)} frames of prior episode {key!r} (another prior?)"
            )
        cameras = {k: _slice_camera(c, idx) for k, c in pep.cameras.items()}
        attrs = {k: v for k, v in a.items() if k not in (LEAN_CAMERAS, LEAN_SIZE)}
        return dataclasses.replace(ep, cameras=cameras, attrs=attrs)
