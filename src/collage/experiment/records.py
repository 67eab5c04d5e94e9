"""The records of a run that its statistics are computed from: rollouts (`EvalRecord`),
offline scores (`OfflineRecord`) and modality weights (`TaskWeights`).

A layer below both `collage.experiment.results` (which holds them in `RunResults` and
saves them) and `collage.experiment.stats` (which reads them): results.py computes the
statistics on save, so the records cannot live there without an import circle.
`collage.experiment.results` re-exports them.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class EvalRecord:
    """The rollouts of one policy: target task × method × seed.

    `successes[e]` and `start_seeds[e]` belong to episode e (the simulator seed it started
    from: the same for every method and training seed, so records pair up by episode).
    Both are empty in results.json files written before they were recorded.
    """

    task: str
    method: str
    seed: int
    success_rate: float
    episodes: int
    successes: tuple[bool, ...] = ()
    start_seeds: tuple[int, ...] = ()
    # the training step of the evaluated policy (0 in files written before curves)
    step: int = 0

    def __post_init__(self) -> None:
        if self.successes and len(self.successes) != self.episodes:
            raise ValueError(
                f"{self.task}/{self.method}/seed {self.seed}: {len(self.successes)} "
                f"per-episode records for {self.episodes} episodes"
            )
        if self.start_seeds and len(self.start_seeds) != len(self.successes):
            raise ValueError(
                f"{self.task}/{self.method}/seed {self.seed}: start seeds and successes differ "
                "in length"
            )

    @classmethod
    def from_eval(
        cls, task: str, method: str, seed: int, doc: Mapping[str, Any], step: int = 0
    ) -> EvalRecord:
        """From an evaluate stage's eval.json (`EvalResult.to_dict()`), episodes in order."""
        episodes = sorted(doc.get("episodes", []), key=lambda e: int(e["episode"]))
        return cls(
            task,
            method,
            seed,
            float(doc["success_rate"]),
            len(episodes),
            tuple(bool(e["success"]) for e in episodes),
            tuple(int(e["seed"]) for e in episodes),
            step,
        )

    @classmethod
    def from_json(cls, raw: Mapping[str, Any]) -> EvalRecord:
        return cls(
            **{
                **raw,
                "successes": tuple(bool(x) for x in raw.get("successes", ())),
                "start_seeds": tuple(int(x) for x in raw.get("start_seeds", ())),
            }
        )


@dataclass(frozen=True)
class OfflineRecord:
    """One policy of offline evaluation: target task × method × seed × fold, scored on the
    fold's held-out target demonstration (collage.policy.offline: log-likelihoods in raw
    action units, higher is better; squared action errors, lower is better; the names are
    collage.experiment.stats.OFFLINE_METRICS)."""

    task: str
    method: str
    seed: int
    fold: int
    log_likelihood: float
    log_likelihood_chunk: float
    mse: float
    mse_chunk: float
    anchors: int


@dataclass(frozen=True)
class TaskWeights:
    """COLLAGE's modality weights for one target task, with the scores behind them."""

    task: str
    seed: int
    weights: Mapping[str, float]
    scores: Mapping[str, float] = field(default_factory=dict)
    method: str = "collage"  # the weighted method they belong to
    # softmax(S / T)'s T and how S reduced the target pairs ("mean"/"sum"); S is a
    # log-likelihood summed over `action_dim` action dimensions (0, "": not recorded), or
    # with `score_scale` "per-dimension" that sum / action_dim (what the softmax read)
    temperature: float = 0.0
    reduction: str = ""
    action_dim: int = 0
    score_scale: str = "sum"
