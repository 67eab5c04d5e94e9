"""The preview stage: frames of each target segment and its top matches, for the report."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from collage.data.episode import Dataset, Episode
from collage.errors import UserError
from collage.experiment.graph import Stage, stage
from collage.experiment.results import Preview, PreviewMatch, save_previews
from collage.experiment.stages.common import MATCHES, PREVIEW, SUMMARY, open_data, read_json
from collage.experiment.stages.retrieval import load_segments
from collage.retrieval.matches import Match

THUMB = 128  # a figure draws frames about an inch wide: larger frames only fill the file


def _thumbs(frames: np.ndarray) -> np.ndarray:
    h, w = frames.shape[1:3]
    scale = THUMB / max(h, w)
    if scale >= 1.0:
        return frames
    import cv2

    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    return np.stack([cv2.resize(f, size, interpolation=cv2.INTER_AREA) for f in frames])


def _sample_frames(ep: Episode, start: int, end: int, camera: str, n: int) -> np.ndarray:
    cam = ep.cameras[camera]
    assert cam.rgb is not None
    idx = np.unique(np.linspace(start, max(start, end - 1), n).round().astype(np.int64))
    return _thumbs(np.asarray(cam.rgb[idx], dtype=np.uint8))


def _pad_frames(frames: np.ndarray, n: int) -> np.ndarray:
    """Strips of equal length (a short match repeats its last frame)."""
    if len(frames) >= n:
        return frames[:n]
    return np.concatenate([frames, np.repeat(frames[-1:], n - len(frames), axis=0)])


def _has_rgb(ep: Episode, camera: str) -> bool:
    return camera in ep.cameras and ep.cameras[camera].rgb is not None


def _chosen(segments: list[dict[str, Any]], which: int | None, task: str) -> list[int]:
    if which is None:
        return list(range(len(segments)))
    if not 0 <= which < len(segments):
        raise UserError(
            f"[segment].preview = {which}: the target of {task} has {len(segments)} "
            f"segment(s) (0..{len(segments) - 1})"
        )
    return [which]


@stage("preview", version=2, cost=0.5)
class MakePreview(Stage):
    """Every target segment's frames (or only segment `segment`, its index in
    segments.json) and, per retrieved set, its top matches' frames, or why it has none.
    Version 2: every segment and the notes, instead of the first segment alone.

    Inputs: target, prior, segments, set:<name> for each retrieved set shown; `kinds`:
    each set's retrieval kind, `pattern`: S-DTW's step pattern (the notes' reasons)."""

    task: str
    sets: tuple[str, ...]
    kinds: tuple[str, ...]
    pattern: str
    segment: int | None = None
    frames: int = 6
    top: int = 2

    def run(self, inputs: Mapping[str, Path], work: Path) -> None:
        from collage.retrieval import read_matches

        target, prior = open_data(inputs["target"]), open_data(inputs["prior"])
        segments = load_segments(inputs["segments"])
        if not segments or not len(target):
            return
        sets = {
            name: (
                read_matches(inputs[f"set:{name}"] / MATCHES),
                list(read_json(inputs[f"set:{name}"] / SUMMARY).get("notes", [])),
                kind,
            )
            for name, kind in zip(self.sets, self.kinds, strict=True)
        }
        ctx = _Prior(prior, {prior[i].key: i for i in range(len(prior))}, prior.lengths().tolist())
        previews = [
            self._one(j, segments[j], target, ctx, sets)
            for j in _chosen(segments, self.segment, self.task)
        ]
        shown = [p for p in previews if p is not None]
        if shown:  # none: the target has no RGB camera to show
            save_previews(work / PREVIEW, shown)

    def _one(
        self,
        j: int,
        seg: Mapping[str, Any],
        target: Dataset,
        ctx: _Prior,
        sets: Mapping[str, tuple[list[Match], list[str], str]],
    ) -> Preview | None:
        from collage.retrieval.kinds import RETRIEVAL_KINDS
        from collage.retrieval.unmatched import not_shown, why_unmatched

        ep = target[int(seg["episode"])]
        cams = [c for c in sorted(ep.cameras) if _has_rgb(ep, c)]
        if not cams:
            return None
        camera, prior, index = cams[0], ctx.data, ctx.index
        start, end = int(seg["start"]), int(seg["end"])
        tframes = _sample_frames(ep, start, end, camera, self.frames)
        chosen: list[PreviewMatch] = []
        frames: list[np.ndarray] = []
        notes: dict[str, str] = {}
        for name, (matches, set_notes, kind) in sets.items():
            per_episode = RETRIEVAL_KINDS[kind].per_episode
            mine = _segment_matches(matches, ep.key, start, end, per_episode)
            top = sorted(mine, key=lambda m: m.sort_key())[: self.top]
            drawable = [m for m in top if _has_rgb(prior[index[m.episode_key]], camera)]
            if not mine:
                notes[name] = why_unmatched(
                    end - start,
                    ctx.lengths,
                    kind=kind,
                    pattern=self.pattern,
                    per_episode=per_episode,
                    episode_key=ep.key,
                    notes=set_notes,
                )
            elif not drawable:
                notes[name] = not_shown(len(top), camera, [m.episode_key for m in top])
            for rank, m in enumerate(drawable):
                frames.append(_match_frames(prior[index[m.episode_key]], m, camera, self.frames))
                chosen.append(
                    PreviewMatch(
                        retrieval=name,
                        rank=rank,
                        source_task=prior[index[m.episode_key]].task,
                        episode_key=m.episode_key,
                        start=int(m.start),
                        end=int(m.end),
                        cost=float(m.cost),
                    )
                )
        return Preview(
            task=self.task,
            episode_key=ep.key,
            start=start,
            end=end,
            target=tframes,
            matches=tuple(chosen),
            frames=tuple(_pad_frames(f, len(tframes)) for f in frames),
            segment=j,
            notes=notes,
        )


@dataclass(frozen=True)
class _Prior:
    data: Dataset
    index: Mapping[str, int]  # episode key -> position
    lengths: list[int]


def _segment_matches(
    matches: Sequence[Match], key: str, start: int, end: int, per_episode: bool
) -> list[Match]:
    """A segment's own matches; a kind matching whole demonstrations has none per segment,
    so its matches for the segment's demonstration stand for it."""
    if per_episode:
        return [m for m in matches if m.target_episode in (key, "*")]
    return [m for m in matches if (m.seg_start, m.seg_end, m.target_episode) == (start, end, key)]


def _match_frames(pep: Episode, m: Match, camera: str, n: int) -> np.ndarray:
    # A single-state match (BR/FR) is shown with a few frames around it.
    lo = max(0, m.start - 5) if m.end - m.start == 1 else m.start
    hi = min(len(pep), m.end + 5) if m.end - m.start == 1 else m.end
    return _sample_frames(pep, lo, hi, camera, n)
