"""Trajectory-level language retrieval (COLLAGE's LANG modality).

A prior demo is selected when the cosine similarity of its instruction embedding to a
target instruction embedding reaches the threshold (COLLAGE: 0.90 with ada-002). The data
budget (the number of frames the visual modality retrieved) is spread evenly over the
selected demos; a demo shorter than its share gives all its frames and the rest is shared
among the others. Each demo contributes one contiguous window, and the windows tile the
demos' phases: the i-th (from 0) of n windows cut from their demos starts at phase
i / (n - 1) of its demo's slack (one alone: 1/2), so the set holds every phase of the task
(its start, middle and end), not the middle of every demo. (This is revision 1: the
centred windows of revision 0 gave sets that were precise by task label yet missed the
task's beginning and end; docs/retrieval.md has what the positive control measured.)
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from collage.errors import UserError
from collage.features.types import FrameEmbeddings
from collage.retrieval.matches import Match

log = logging.getLogger(__name__)

# Measured on LIBERO-10 vs LIBERO-90 and Meta-World ML45 test vs train instructions with
# all-MiniLM-L6-v2 (docs/retrieval.md): same-subtask pairs score 0.70-1.0, pairs that only
# share an object or verb 0.45-0.70, the 95th percentile of all pairs is 0.60.
THRESHOLDS: dict[str, float] = {"ada-002": 0.90, "minilm": 0.70}


@dataclass(frozen=True)
class LanguageParams:
    """threshold: minimum cosine similarity; fallback_top: demos kept when none passes."""

    threshold: float = THRESHOLDS["minilm"]
    fallback_top: int = 1

    def __post_init__(self) -> None:
        if not -1.0 <= self.threshold <= 1.0:
            raise UserError(f"language threshold: must be in [-1, 1], got {self.threshold}")
        if self.fallback_top < 1:
            raise UserError(f"language fallback_top: must be >= 1, got {self.fallback_top}")


def default_threshold(encoder_id: str) -> float:
    """The documented threshold for an encoder id (ada-002 or MiniLM), else MiniLM's."""
    low = encoder_id.lower()
    if "ada" in low:
        return THRESHOLDS["ada-002"]
    return THRESHOLDS["minilm"]


def _unit(v: np.ndarray, name: str) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    if not np.isfinite(v).all():
        raise UserError(f"{name}: instruction embeddings contain NaN or infinite values")
    norm = np.linalg.norm(v, axis=1, keepdims=True)
    if (norm == 0).any():
        raise UserError(f"{name}: an instruction embedding is all zeros")
    return v / norm


def _closest(n: int) -> str:
    return "single closest episode" if n == 1 else f"{n} closest episodes"


def spread_budget(budget: int, lengths: Sequence[int]) -> list[int]:
    """Frames per demo: as even as possible, never more than a demo has (water-filling)."""
    lengths = [int(n) for n in lengths]
    take = [0] * len(lengths)
    open_ = [i for i, n in enumerate(lengths) if n > 0]
    left = max(0, int(budget))
    while left > 0 and open_:
        share, extra = divmod(left, len(open_))
        nxt = []
        for rank, i in enumerate(open_):
            want = share + (1 if rank < extra else 0)
            got = min(want, lengths[i] - take[i])
            take[i] += got
            left -= got
            if take[i] < lengths[i]:
                nxt.append(i)
        open_ = nxt
    return take


def _check_inputs(
    target: FrameEmbeddings, prior: FrameEmbeddings, prior_lengths: Sequence[int], modality: str
) -> None:
    if len(target) == 0:
        raise UserError("target: no target episodes (empty target embeddings)")
    if len(prior) == 0:
        raise UserError("prior: no prior episodes (empty prior embeddings)")
    if target.dim != prior.dim:
        raise UserError(
            f"{modality}: target embedding dimension {target.dim} does not match the prior's"
            f" {prior.dim}"
        )
    if len(prior_lengths) != len(prior):
        raise ValueError("prior_lengths must have one entry per prior episode")


def retrieve_language(
    target: FrameEmbeddings,
    prior: FrameEmbeddings,
    prior_lengths: Sequence[int],
    budget: int,
    *,
    params: LanguageParams | None = None,
    modality: str = "language",
    prior_dataset: str = "",
    notes: list[str] | None = None,
) -> list[Match]:
    """Demos whose instruction matches the target's, windowed to share `budget` frames.

    target/prior: per-episode embeddings (one row per demo). prior_lengths: frames per
    prior demo. Matches are ranked by similarity (cost = 1 − cosine); seg_start/seg_end
    are -1 (the match answers the whole target episode named in target_episode).
    `notes`, when given, receives one line per fallback: no demo at the threshold (the
    closest kept), or selected demos too short for the budget.
    """
    notes = [] if notes is None else notes
    params = params or LanguageParams()
    _check_inputs(target, prior, prior_lengths, modality)
    t_rows = target.vectors[target.offsets[:-1]]
    p_rows = prior.vectors[prior.offsets[:-1]]
    sim = _unit(t_rows, "target") @ _unit(p_rows, "prior").T  # [T, P]
    best_t = sim.argmax(axis=0)
    best = sim[best_t, np.arange(sim.shape[1])]
    order = np.lexsort((np.arange(len(best)), -best))
    selected = [int(i) for i in order if best[i] >= params.threshold]
    if not selected:
        selected = [int(i) for i in order[: params.fallback_top]]
        log.warning(
            "%s: no prior instruction reaches similarity %.3f; falling back to the %d most"
            " similar (best %.3f: %r)",
            modality,
            params.threshold,
            len(selected),
            float(best[order[0]]),
            prior.episode_keys[int(order[0])],
        )
        kept = ", ".join(repr(prior.episode_keys[i]) for i in selected)
        notes.append(
            f"no prior instruction reached the similarity threshold {params.threshold:.2f} "
            f"(best {float(best[order[0]]):.3f}); kept the {_closest(len(selected))}: {kept}"
        )
    else:
        log.info(
            "%s: %d prior demos at similarity >= %.3f", modality, len(selected), params.threshold
        )
    takes = spread_budget(budget, [prior_lengths[i] for i in selected])
    if sum(takes) < budget:
        demos = "demo holds" if len(selected) == 1 else "demos hold"
        notes.append(
            f"the {len(selected)} selected {demos} {sum(takes)} frames, fewer "
            f"than the {budget}-frame budget"
        )
    out: list[Match] = []
    cut = [i for i, take in zip(selected, takes, strict=True) if 0 < take < int(prior_lengths[i])]
    # the first window at its demo's start, the last at its end, the rest evenly between
    # (one window alone: centred)
    phase = {i: r / (len(cut) - 1) if len(cut) > 1 else 0.5 for r, i in enumerate(cut)}
    for i, take in zip(selected, takes, strict=True):
        if take == 0:
            continue
        length = int(prior_lengths[i])
        start = int(np.floor((length - take) * phase.get(i, 0.0) + 0.5))
        out.append(
            Match(
                modality=modality,
                target_episode=target.episode_keys[int(best_t[i])],
                seg_start=-1,
                seg_end=-1,
                prior_dataset=prior_dataset,
                episode_key=prior.episode_keys[i],
                episode_index=i,
                start=start,
                end=start + take,
                cost=float(1.0 - best[i]),
                rank=len(out),
            )
        )
    return out
