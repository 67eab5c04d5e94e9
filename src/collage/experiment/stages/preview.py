"""The preview stage: frames of a target segment and its top matches, for the report."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from collage.data.episode import Episode
from collage.experiment.graph import Stage, stage
from collage.experiment.results import Preview, PreviewMatch
from collage.experiment.stages.common import MATCHES, PREVIEW, open_data
from collage.experiment.stages.retrieval import load_segments


def _sample_frames(ep: Episode, start: int, end: int, camera: str, n: int) -> np.ndarray:
    cam = ep.cameras[camera]
    assert cam.rgb is not None
    idx = np.unique(np.linspace(start, max(start, end - 1), n).round().astype(np.int64))
    return np.asarray(cam.rgb[idx], dtype=np.uint8)


def _pad_frames(frames: np.ndarray, n: int) -> np.ndarray:
    """Strips of equal length (a short match repeats its last frame)."""
    if len(frames) >= n:
        return frames[:n]
    return np.concatenate([frames, np.repeat(frames[-1:], n - len(frames), axis=0)])


@stage("preview", cost=0.5)
class MakePreview(Stage):
    """The first target segment's frames and, per retrieved set, its top matches' frames.

    Inputs: target, prior, segments, set:<name> for each retrieved set shown."""

    task: str
    sets: tuple[str, ...]
    frames: int = 6
    top: int = 2

    def run(self, inputs: Mapping[str, Path], work: Path) -> None:
        from collage.retrieval import read_matches

        target, prior = open_data(inputs["target"]), open_data(inputs["prior"])
        segments = load_segments(inputs["segments"])
        if not segments or not len(target):
            return
        seg = segments[0]
        ep = target[int(seg["episode"])]
        cams = [c for c in sorted(ep.cameras) if ep.cameras[c].rgb is not None]
        if not cams:
            return
        camera = cams[0]
        tframes = _sample_frames(ep, int(seg["start"]), int(seg["end"]), camera, self.frames)
        index = {prior[i].key: i for i in range(len(prior))}
        chosen: list[PreviewMatch] = []
        frames: list[np.ndarray] = []
        for name in self.sets:
            matches = read_matches(inputs[f"set:{name}"] / MATCHES)
            mine = [
                m
                for m in matches
                if (m.seg_start, m.seg_end, m.target_episode) == (seg["start"], seg["end"], ep.key)
            ] or [m for m in matches if m.target_episode in (ep.key, "*")]
            for m in sorted(mine, key=lambda m: m.sort_key())[: self.top]:
                pep = prior[index[m.episode_key]]
                if camera not in pep.cameras or pep.cameras[camera].rgb is None:
                    continue
                # A single-state match (BR/FR) is shown with a few frames around it.
                lo = max(0, m.start - 5) if m.end - m.start == 1 else m.start
                hi = min(len(pep), m.end + 5) if m.end - m.start == 1 else m.end
                frames.append(_sample_frames(pep, lo, hi, camera, self.frames))
                chosen.append(
                    PreviewMatch(
                        retrieval=name,
                        rank=len([c for c in chosen if c.retrieval == name]),
                        source_task=pep.task,
                        episode_key=m.episode_key,
                        start=int(m.start),
                        end=int(m.end),
                        cost=float(m.cost),
                    )
                )
        Preview(
            task=self.task,
            episode_key=ep.key,
            start=int(seg["start"]),
            end=int(seg["end"]),
            target=tframes,
            matches=tuple(chosen),
            frames=tuple(_pad_frames(f, len(tframes)) for f in frames),
        ).save(work / PREVIEW)
