"""Retrieval precision against task labels: how much of a retrieved set is relevant.

Where the prior's episodes carry task labels (`Episode.task`: the Meta-World provenance
task, else the instruction) and the run knows which prior tasks are relevant to a target
(`[data].relevant`, or by default the target's own task when the prior holds it), each
retrieved set (modality) and target gets

- precision: the share of the set's distinct prior frames that come from relevant tasks;
- recall: the share of the prior's relevant frames that the set holds;
- chance: the relevant share of the prior's frames (the precision of a random draw).

Frames are counted over the matched spans [start, end) of `matches.parquet`, before the
windows' padding, each prior frame once however many matches cover it. Computed by the
runner from the retrieve stages' outputs and the prior's labels, so no stage's output or
key depends on it. A label says what task an episode demonstrates, not whether it helps:
a precise set can still hurt (a reverse task looks alike and has the opposite goal).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Protocol

# where a target's relevant tasks came from
FROM_CONFIG = "[data].relevant"
OWN_TASK = "own task"


class _Span(Protocol):
    episode_index: int
    start: int
    end: int


@dataclass(frozen=True)
class PriorLabels:
    """The prior's task label and length per episode index (as the matches index it)."""

    tasks: tuple[str, ...]
    lengths: tuple[int, ...]

    def __post_init__(self) -> None:
        if len(self.tasks) != len(self.lengths):
            raise ValueError("PriorLabels: one task and one length per episode")

    @classmethod
    def of(cls, episodes: Iterable[object]) -> PriorLabels:
        """From a dataset's episodes (each with `.task` and a length)."""
        tasks, lengths = [], []
        for ep in episodes:
            tasks.append(str(ep.task))  # type: ignore[attr-defined]
            lengths.append(len(ep))  # type: ignore[arg-type]
        return cls(tuple(tasks), tuple(lengths))

    def frames_of(self, tasks: Iterable[str]) -> int:
        wanted = set(tasks)
        return sum(n for t, n in zip(self.tasks, self.lengths, strict=True) if t in wanted)


@dataclass(frozen=True)
class SetPrecision:
    """One retrieved set of one target against the relevant prior tasks. Shares in [0, 1];
    None where undefined (an empty set; no relevant frame in the prior)."""

    task: str  # the target task
    retrieval: str  # the retrieved set (a modality, or e.g. visual-k400)
    relevant: tuple[str, ...]  # the prior tasks counted as relevant
    source: str  # FROM_CONFIG or OWN_TASK
    frames: int  # distinct prior frames in the set
    relevant_frames: int  # of them, from relevant tasks
    prior_frames: int
    prior_relevant_frames: int
    precision: float | None
    recall: float | None
    chance: float | None


def relevant_tasks(
    target: str,
    relevant: Mapping[str, Sequence[str]],
    prior: PriorLabels,
    own_task: str | None = None,
) -> tuple[tuple[str, ...], str] | None:
    """The prior tasks relevant to `target`, and where they came from: its entry in
    `relevant` (`[data].relevant`); else its own task (`own_task`, default the target's
    name) when the prior holds episodes of it (a control whose prior holds the targets'
    own demonstrations); else None (no precision for it)."""
    if target in relevant:
        return tuple(relevant[target]), FROM_CONFIG
    own = own_task if own_task is not None else target
    if own in prior.tasks:
        return (own,), OWN_TASK
    return None


def distinct_frames(spans: Iterable[_Span], lengths: Sequence[int]) -> dict[int, int]:
    """Per prior episode, the frames that the spans cover (each frame once), clipped to
    the episode."""
    by_episode: dict[int, list[tuple[int, int]]] = defaultdict(list)
    for m in spans:
        n = lengths[m.episode_index]
        start, end = max(0, int(m.start)), min(n, int(m.end))
        if end > start:
            by_episode[m.episode_index].append((start, end))
    out: dict[int, int] = {}
    for ep, spans_ in by_episode.items():
        covered, reach = 0, 0
        for start, end in sorted(spans_):
            if end > reach:
                covered += end - max(start, reach)
                reach = end
        out[ep] = covered
    return out


def set_precision(
    task: str,
    retrieval: str,
    matches: Iterable[_Span],
    prior: PriorLabels,
    relevant: Sequence[str],
    source: str = FROM_CONFIG,
) -> SetPrecision:
    """Precision, recall and chance of one retrieved set (`matches`: its spans)."""
    wanted = set(relevant)
    frames = distinct_frames(matches, prior.lengths)
    total = sum(frames.values())
    hits = sum(n for ep, n in frames.items() if prior.tasks[ep] in wanted)
    prior_frames = sum(prior.lengths)
    prior_relevant = prior.frames_of(wanted)
    return SetPrecision(
        task=task,
        retrieval=retrieval,
        relevant=tuple(relevant),
        source=source,
        frames=total,
        relevant_frames=hits,
        prior_frames=prior_frames,
        prior_relevant_frames=prior_relevant,
        precision=hits / total if total else None,
        recall=hits / prior_relevant if prior_relevant else None,
        chance=prior_relevant / prior_frames if prior_frames else None,
    )
