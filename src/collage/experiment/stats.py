"""Statistics of a run's evaluations: intervals, paired differences, curves, weight ranks.

Computed from `RunResults` alone (so from `results.json`, without the run's models), pure
numpy and deterministic: the bootstrap's generator is seeded from `seed` (recorded in the
output) and from the names of what it compares, so one comparison's interval does not
change when a method is added to or removed from the run.

- **cells** (per method × task, and the average over tasks): success rate (%) mean ±
  population std over seeds (ddof=0, as the paper's tables and the report's Table 1), and
  a Wilson score interval for the proportion of successes over all rollouts of all seeds
  pooled (n = seeds × rollouts). The average's interval pools the rollouts of every task,
  which for equal rollouts per task is conservative for the mean of the task rates (the
  binomial variance of the pooled rate is at least the stratified one). Beside it, the
  "seeds+episodes" interval (below).
- **differences**: for each reference of `REFERENCES` (COLLAGE, BC), its paired difference
  with every other method, in percentage points: COLLAGE − X, and X − BC (a reference that
  is a baseline is subtracted, so a positive number always favours the retrieval method).
  Paired by (training seed, episode): episode e of every method and seed starts from the
  same simulator state. Two percentile bootstrap intervals:
  "episodes" resamples the paired (seed, episode) units within each task as if
  independent, so it describes the rollout noise of the policies this run trained;
  "seeds+episodes" (hierarchical) resamples the training seeds, then the episodes within
  each drawn seed, so it also counts what another training seed would give, and is the
  one a claim about a method rests on. Both are stratified by task: for the average each
  replicate draws within every task independently and averages the task means.
- **curve** / **curve_differences** (runs with `[eval].at_steps`): the cells and the paired
  differences to BC at each training step, over the final policies' rollouts and those of
  the training's snapshots (`RunResults.curve`). Every point is a checkpoint of one
  training whose learning-rate schedule spans all its steps, not a shorter run.
- **spearman**: per task, Spearman's ρ between COLLAGE's modality weights and the success
  rates of the single-modality methods (average ranks for ties), or, on a task without
  their rollouts, their held-out log-likelihoods (offline evaluation); undefined (None),
  not 0, when fewer than 3 modalities pair up or either side is constant.
  **precision_ranks**: the same ρ between the weights and each modality's retrieval
  precision (`RunResults.precision`, collage.experiment.precision).
- **rankings** / **ranking_differences**: per task and on AVERAGE, the methods best first
  by the score the run has (rollout success; without rollouts the held-out
  log-likelihood, `RANK_OFFLINE`), and the paired difference best − each other method
  with both intervals; a method whose deciding interval (seeds+episodes or seeds+folds
  with several training seeds, else episodes or folds) holds 0, or that cannot be paired,
  is not separated from the best.

The paired statistics are generic over records of (task, method, seed, unit) → value
(`Sample`): rollout successes here, and any other per-unit score (e.g. held-out
log-likelihoods) through `paired_differences` with its own `scale`.

Why not `rliable`: its stratified bootstrap is a few lines (below) and it would pull in a
dependency with arch and scipy; it also resamples runs only, with no level for the
episodes within a run. `hierarchical_means` with one unit per seed is rliable's stratified
bootstrap over runs; tests/test_stats.py checks it against a direct index-resampling
implementation and against the two-stage bootstrap's closed-form variance.
"""

from __future__ import annotations

import zlib
from collections import OrderedDict, defaultdict
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from functools import partial
from statistics import NormalDist
from typing import Any, Protocol

import numpy as np

from collage.experiment.methods import METHODS
from collage.experiment.precision import SetPrecision
from collage.experiment.records import EvalRecord, OfflineRecord, TaskWeights


class RunRecords(Protocol):
    """What the statistics read of a run: `collage.experiment.results.RunResults`, which
    computes them when it is saved, so this module names it by what it reads instead of
    importing it (records are read, never made, here)."""

    tasks: list[str]
    methods: list[str]
    seeds: list[int]
    evaluations: list[EvalRecord]
    curve: list[EvalRecord]
    offline: list[OfflineRecord]
    weights: list[TaskWeights]
    precision: list[SetPrecision]


VERSION = 4  # 3: rankings (which method to deploy), ρ against offline scores; 4: hindsight
# The scores of an OfflineRecord (collage.policy.offline): log-likelihoods in raw action
# units (higher is better) and squared action errors (lower is better).
OFFLINE_METRICS = ("log_likelihood", "log_likelihood_chunk", "mse", "mse_chunk")
AVERAGE = "Avg."  # the `task` of the average over tasks (the report's last column)
CONFIDENCE = 0.95
RESAMPLES = 10_000
SEED = 0
WEIGHTED = "collage"  # the method whose weights the Spearman ranks read
# Pseudo-methods of the hindsight comparison (issue: do the weights pick what helps?):
# per target its best single-modality method, and the single modality best on average.
ORACLE = "oracle"
BEST_SINGLE = "best-single"


@dataclass(frozen=True)
class PairedReference:
    """A method every other one is compared with, paired: `method − other` when `ahead`
    (the method under test), else `other − method` (a baseline)."""

    method: str
    ahead: bool

    def pair(self, other: str) -> tuple[str, str]:
        """(minuend, subtrahend) of the difference with `other`."""
        return (self.method, other) if self.ahead else (other, self.method)


REFERENCES: tuple[PairedReference, ...] = (
    PairedReference("collage", True),
    PairedReference("bc", False),
)
CURVE_REFERENCES: tuple[PairedReference, ...] = (PairedReference("bc", False),)


@dataclass(frozen=True)
class CellStats:
    """One method on one task (or on AVERAGE) at one training step. Rates in percent."""

    method: str
    task: str
    seeds: tuple[int, ...]
    rollouts_per_seed: int | None  # None when seeds ran different numbers of rollouts
    n: int  # rollouts pooled over seeds (over tasks too for AVERAGE)
    successes: int
    mean: float  # mean over seeds of each seed's rate (AVERAGE: of each seed's task mean)
    std: float  # population std over seeds (ddof=0)
    lo: float  # Wilson score interval of successes / n
    hi: float
    # hierarchical (seeds+episodes) percentile bootstrap interval of the pooled rate;
    # None without per-episode records
    seeds_lo: float | None = None
    seeds_hi: float | None = None
    step: int = 0  # the training step of the evaluated policies (0: not recorded)


@dataclass(frozen=True)
class PairedDifference:
    """`minuend − subtrahend` on one task (or AVERAGE) at one training step, percentage
    points, with the "episodes" and the "seeds+episodes" bootstrap intervals."""

    task: str
    reference: str  # the reference whose table it belongs to
    other: str  # the method compared with it
    minuend: str
    subtrahend: str
    units: int  # paired (seed, episode) units (summed over tasks for AVERAGE)
    mean: float | None
    lo: float | None  # episodes only
    hi: float | None
    excludes_zero: bool
    note: str = ""
    seeds: int = 0  # training seeds paired (the fewest of any task for AVERAGE)
    seeds_lo: float | None = None  # seeds+episodes
    seeds_hi: float | None = None
    seeds_excludes_zero: bool = False
    step: int = 0

    def deciding(self, several: bool) -> tuple[float | None, float | None, bool]:
        """(lo, hi, excludes 0) of the interval a claim rests on: seeds+episodes when
        `several` training seeds were paired, else the episodes'."""
        if several:
            return self.seeds_lo, self.seeds_hi, self.seeds_excludes_zero
        return self.lo, self.hi, self.excludes_zero


@dataclass(frozen=True)
class WeightRank:
    """Spearman ρ between COLLAGE's weights and single-modality success on one task."""

    task: str
    modalities: tuple[str, ...]
    weights: tuple[float, ...]
    success: tuple[float, ...]  # percent, mean over seeds of the method of that modality
    rho: float | None
    note: str = ""
    # what `success` holds: "success" (rollouts, percent) or the offline metric (a task
    # without single-modality rollouts: their held-out log-likelihoods)
    score: str = "success"
    step: int = 0  # the training step of the success rates (curve_spearman: every step)


@dataclass(frozen=True)
class PrecisionRank:
    """Spearman ρ between COLLAGE's weights and its retrieved sets' precision on one task
    (`RunResults.precision`, collage.experiment.precision)."""

    task: str
    modalities: tuple[str, ...]
    weights: tuple[float, ...]
    precision: tuple[float, ...]  # shares in [0, 1]
    rho: float | None
    note: str = ""


@dataclass(frozen=True)
class OfflineCell:
    """One method on one task (or AVERAGE) in offline evaluation: the mean of `metric`
    (OFFLINE_METRICS) over its held-out folds and training
    seeds, with the seeds+folds bootstrap interval (seeds, then folds within each)."""

    method: str
    task: str
    metric: str
    units: int  # (seed, fold) pairs (summed over tasks for AVERAGE)
    seeds: int
    mean: float
    lo: float
    hi: float


@dataclass(frozen=True)
class OfflineDifference(PairedDifference):
    """A paired difference (method − BC, paired by training seed and fold) of `metric`,
    in its own units: "lo"/"hi" over folds only, "seeds_lo"/"seeds_hi" over seeds+folds."""

    metric: str = ""


@dataclass(frozen=True)
class OfflineValidity:
    """Does an offline score rank methods as rollouts do? Spearman's ρ over the method ×
    task pairs that have both, between the pair's mean offline `metric` and its success
    rate, with a percentile bootstrap interval over the pairs. A log-likelihood that
    means something correlates positively, an error negatively."""

    metric: str
    pairs: int
    rho: float | None
    lo: float | None
    hi: float | None
    note: str = ""


@dataclass(frozen=True)
class RankDifference(PairedDifference):
    """best − `other` on one task (or AVERAGE): `reference` is the best method, `score`
    the ranking's ("success": percentage points; else an offline metric, its units)."""

    score: str = ""


@dataclass(frozen=True)
class Ranking:
    """The methods on one task (or AVERAGE) by `score`, best first: which to deploy.

    means/los/his: each method's score and its interval (success: seeds+episodes with
    several seeds, else Wilson; offline: seeds+folds). `within`: the methods not separated
    from `best` (the deciding interval of best − method holds 0, or they cannot be
    paired: `unpaired`), in rank order."""

    task: str
    score: str  # "success" or an OFFLINE_METRICS name
    interval: str  # the interval of the differences that decides: "seeds+episodes", ...
    methods: tuple[str, ...]
    means: tuple[float, ...]
    los: tuple[float | None, ...]
    his: tuple[float | None, ...]
    best: str
    within: tuple[str, ...] = ()
    unpaired: tuple[str, ...] = ()


@dataclass(frozen=True)
class Hindsight:
    """The single-modality methods at one training step, chosen in hindsight. On a task:
    `best`, the single-modality method with the highest mean success there (the oracle's
    pick); on AVERAGE: `best`, the one highest on the average over targets (BEST_SINGLE).
    The ORACLE and BEST_SINGLE cells (`Statistics.hindsight_cells`) and the weighted
    methods' paired differences with them (`hindsight_differences`) go with it."""

    task: str
    step: int
    best: str
    singles: tuple[str, ...]  # the single-modality methods it chose among


@dataclass(frozen=True)
class Statistics:
    version: int
    confidence: float
    std: str
    interval: str
    references: tuple[str, ...]
    bootstrap_resamples: int
    bootstrap_seed: int
    hierarchical: str = ""
    cells: tuple[CellStats, ...] = ()
    differences: tuple[PairedDifference, ...] = ()
    spearman: tuple[WeightRank, ...] = ()
    notes: tuple[str, ...] = ()
    # learning curves: every step's cells and differences to CURVE_REFERENCES (the final
    # step's too); empty for runs without snapshots
    curve_steps: tuple[int, ...] = ()
    curve: tuple[CellStats, ...] = ()
    curve_differences: tuple[PairedDifference, ...] = ()
    precision_ranks: tuple[PrecisionRank, ...] = ()
    # offline evaluation (RunResults.offline): cells and differences to BC per metric
    offline: tuple[OfflineCell, ...] = ()
    offline_differences: tuple[OfflineDifference, ...] = ()
    offline_validity: tuple[OfflineValidity, ...] = ()
    rankings: tuple[Ranking, ...] = ()
    ranking_differences: tuple[RankDifference, ...] = ()
    # every single modality in hindsight, at each step (the curve's, else the final one)
    hindsight: tuple[Hindsight, ...] = ()
    hindsight_cells: tuple[CellStats, ...] = ()
    hindsight_differences: tuple[PairedDifference, ...] = ()
    curve_spearman: tuple[WeightRank, ...] = ()

    def ranking(self, task: str) -> Ranking | None:
        return next((r for r in self.rankings if r.task == task), None)

    def ranking_difference(self, other: str, task: str) -> RankDifference | None:
        """best − `other` on `task` (None for the best itself)."""
        r = self.ranking(task)
        return next(
            (
                d
                for d in self.ranking_differences
                if r is not None and d.reference == r.best and d.other == other and d.task == task
            ),
            None,
        )

    def cell(self, method: str, task: str) -> CellStats | None:
        return next((c for c in self.cells if c.method == method and c.task == task), None)

    def difference(
        self, other: str, task: str, reference: str = "collage"
    ) -> PairedDifference | None:
        """The final policies' difference of `reference` with `other` on `task`."""
        return next(
            (
                d
                for d in self.differences
                if d.reference == reference and d.other == other and d.task == task
            ),
            None,
        )

    def curve_cell(self, method: str, task: str, step: int) -> CellStats | None:
        return next(
            (c for c in self.curve if c.method == method and c.task == task and c.step == step),
            None,
        )

    def curve_difference(
        self, other: str, task: str, step: int, reference: str = "bc"
    ) -> PairedDifference | None:
        return next(
            (
                d
                for d in self.curve_differences
                if d.reference == reference
                and d.other == other
                and d.task == task
                and d.step == step
            ),
            None,
        )

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, raw: Mapping[str, Any]) -> Statistics:
        """Raises KeyError/TypeError on a malformed section (the caller says which file)."""

        def tup(v: Any) -> Any:
            return tuple(v) if isinstance(v, list) else v

        def rows(kind: type, items: Sequence[Mapping[str, Any]]) -> tuple[Any, ...]:
            return tuple(kind(**{k: tup(v) for k, v in r.items()}) for r in items)

        return cls(
            **{
                **raw,
                "references": tuple(raw["references"]),
                "cells": rows(CellStats, raw.get("cells", [])),
                "differences": rows(PairedDifference, raw.get("differences", [])),
                "spearman": rows(WeightRank, raw.get("spearman", [])),
                "notes": tuple(raw.get("notes", [])),
                "curve_steps": tuple(raw.get("curve_steps", [])),
                "curve": rows(CellStats, raw.get("curve", [])),
                "curve_differences": rows(PairedDifference, raw.get("curve_differences", [])),
                "precision_ranks": rows(PrecisionRank, raw.get("precision_ranks", [])),
                "offline": rows(OfflineCell, raw.get("offline", [])),
                "offline_differences": rows(OfflineDifference, raw.get("offline_differences", [])),
                "offline_validity": rows(OfflineValidity, raw.get("offline_validity", [])),
                "rankings": rows(Ranking, raw.get("rankings", [])),
                "ranking_differences": rows(RankDifference, raw.get("ranking_differences", [])),
                "hindsight": rows(Hindsight, raw.get("hindsight", [])),
                "hindsight_cells": rows(CellStats, raw.get("hindsight_cells", [])),
                "hindsight_differences": rows(
                    PairedDifference, raw.get("hindsight_differences", [])
                ),
                "curve_spearman": rows(WeightRank, raw.get("curve_spearman", [])),
            }
        )


# --- primitives ------------------------------------------------------------------------------


def z_value(confidence: float = CONFIDENCE) -> float:
    """Two-sided standard normal quantile (1.95996… for 95%)."""
    return NormalDist().inv_cdf(0.5 + confidence / 2)


def wilson_interval(successes: int, n: int, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion, as fractions in [0, 1]."""
    if n <= 0:
        raise ValueError("wilson_interval: n must be positive")
    if not 0 <= successes <= n:
        raise ValueError(f"wilson_interval: {successes} successes out of {n}")
    z = z_value(confidence)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z / denom * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    # Clip the rounding at the ends (0 successes: lo is 0 exactly, in theory).
    return max(0.0, float(centre - half)), min(1.0, float(centre + half))


def average_ranks(values: Sequence[float]) -> np.ndarray:
    """Ranks 1..n, ties sharing the mean of the ranks they span."""
    x = np.asarray(values, dtype=np.float64)
    order = np.argsort(x, kind="stable")
    ranks = np.empty(len(x))
    sorted_x = x[order]
    i = 0
    while i < len(x):
        j = i
        while j + 1 < len(x) and sorted_x[j + 1] == sorted_x[i]:
            j += 1
        ranks[order[i : j + 1]] = (i + j) / 2 + 1
        i = j + 1
    return ranks


def spearman(
    a: Sequence[float],
    b: Sequence[float],
    what: str = "success rates",
    paired: str = "a single-modality result",
) -> tuple[float | None, str]:
    """(ρ, why undefined): Pearson correlation of average ranks; None when undefined.
    `what`: the second side's name, `paired`: what a modality needs to count (notes)."""
    if len(a) != len(b):
        raise ValueError("spearman: sequences of different lengths")
    if len(a) < 3:
        n = len(a)
        return (
            None,
            f"undefined: {n} modalit{'y' if n == 1 else 'ies'} with "
            f"{paired.removeprefix('a ')} (needs 3)",
        )
    ra, rb = average_ranks(a), average_ranks(b)
    for name, r in (("weights", ra), (what, rb)):
        if np.all(r == r[0]):
            return None, f"undefined: the {name} are all equal"
    ra, rb = ra - ra.mean(), rb - rb.mean()
    rho = float(ra @ rb / np.sqrt((ra @ ra) * (rb @ rb)))
    return max(-1.0, min(1.0, rho)), ""


def _generator(seed: int, *names: str) -> np.random.Generator:
    return np.random.default_rng([seed, *(zlib.crc32(n.encode()) for n in names)])


def bootstrap_means(values: np.ndarray, resamples: int, rng: np.random.Generator) -> np.ndarray:
    """`resamples` means of `values` resampled with replacement (n draws from n units).

    Drawn as the multinomial counts of the distinct values (success differences take
    three: −1, 0, 1), which has exactly the distribution of drawing n indices, at a cost
    that does not grow with n: a results.json is saved after every evaluation stage.
    """
    values = np.asarray(values, dtype=np.float64)
    if values.size == 0:
        raise ValueError("bootstrap_means: no values")
    n = np.full(resamples, values.size)
    return _value_sums(values, n, rng) / values.size


def _value_sums(values: np.ndarray, n: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Sums of n[b] draws with replacement from `values`, for each b: the multinomial
    counts of its distinct values (a binomial for two, as successes are: the same
    distribution, at half the cost)."""
    distinct, counts = np.unique(values, return_counts=True)
    if distinct.size == 1:
        return n * distinct[0]
    if distinct.size == 2:
        high = rng.binomial(n, counts[1] / values.size)
        return high * distinct[1] + (n - high) * distinct[0]
    return rng.multinomial(n, counts / values.size) @ distinct


def hierarchical_means(
    groups: Sequence[np.ndarray], resamples: int, rng: np.random.Generator
) -> np.ndarray:
    """Two-stage bootstrap: `resamples` means of the units of len(groups) groups (training
    seeds) drawn with replacement, each drawn group's units drawn with replacement.

    A group drawn c times contributes c independent resamples of its n units, whose
    value counts add up to one multinomial of c·n draws: so each replicate costs one
    multinomial per group, whatever n. The replicate is the mean over all drawn units
    (for groups of equal size, the mean of the drawn groups' means). One group: exactly
    `bootstrap_means` on the same generator.
    """
    groups = [np.asarray(g, dtype=np.float64) for g in groups]
    if not groups or any(g.size == 0 for g in groups):
        raise ValueError("hierarchical_means: an empty group")
    if len(groups) == 1:
        return bootstrap_means(groups[0], resamples, rng)
    s = len(groups)
    chosen = rng.multinomial(s, np.full(s, 1 / s), size=resamples)  # [B, groups]
    total = np.zeros(resamples)
    drawn = np.zeros(resamples)
    for j, g in enumerate(groups):
        n = chosen[:, j] * g.size
        total += _value_sums(g, n, rng)
        drawn += n
    return total / drawn


def _percentile_interval(reps: np.ndarray, confidence: float) -> tuple[float, float]:
    alpha = (1 - confidence) / 2
    lo, hi = np.quantile(reps, [alpha, 1 - alpha])
    return float(lo), float(hi)


# --- per-unit records --------------------------------------------------------------------------


@dataclass(frozen=True)
class Sample:
    """The per-unit values of one (task, method, seed): `values[u]` is unit u's, `units[u]`
    what makes it the same unit for every method (an episode's start state, a held-out
    item's id; empty: by position). `missing`: why there are no values (then empty)."""

    values: np.ndarray = field(default_factory=lambda: np.zeros(0))
    units: tuple[Any, ...] = ()
    missing: str = ""


Samples = Mapping[tuple[str, str, int], Sample]  # (task, method, seed) → its units


def samples_of(records: Iterable[EvalRecord]) -> dict[tuple[str, str, int], Sample]:
    """Rollout successes (1/0) per episode, the episodes named by their start states."""
    out: dict[tuple[str, str, int], Sample] = {}
    for r in records:
        key = (r.task, r.method, r.seed)
        if not r.successes:
            out[key] = Sample(missing="no per-episode records (results.json from an older collage)")
        else:
            out[key] = Sample(np.asarray(r.successes, dtype=np.float64), r.start_seeds)
    return out


@dataclass(frozen=True)
class _Replicates:
    units: int
    seeds: int
    mean: float
    episodes: np.ndarray
    hierarchical: np.ndarray


def _paired_seeds(
    a: Mapping[int, Sample], b: Mapping[int, Sample], seeds: Sequence[int], unit: str
) -> tuple[list[np.ndarray] | None, str]:
    """Per training seed, the differences a − b over the units both have, or a reason."""
    diffs: list[np.ndarray] = []
    for s in [s for s in seeds if s in a and s in b]:
        sa, sb = a[s], b[s]
        if sa.missing or sb.missing:
            return None, sa.missing or sb.missing
        if sa.units and sb.units and sa.units != sb.units:
            return None, (
                f"seed {s}: the two methods' {unit}s differ (different start states or items)"
            )
        if sa.values.size != sb.values.size:
            return None, f"seed {s}: the two methods have different numbers of {unit}s"
        if sa.values.size:
            diffs.append(sa.values - sb.values)
    if not diffs:
        return None, "no training seed evaluated for both"
    return diffs, ""


def _row(
    task: str,
    ref: PairedReference,
    other: str,
    step: int,
    rep: _Replicates,
    scale: float,
    confidence: float,
) -> PairedDifference:
    lo, hi = _percentile_interval(rep.episodes, confidence)
    hlo, hhi = _percentile_interval(rep.hierarchical, confidence)
    minuend, subtrahend = ref.pair(other)
    return PairedDifference(
        task,
        ref.method,
        other,
        minuend,
        subtrahend,
        rep.units,
        scale * rep.mean,
        scale * lo,
        scale * hi,
        lo > 0 or hi < 0,
        "",
        rep.seeds,
        scale * hlo,
        scale * hhi,
        hlo > 0 or hhi < 0,
        step,
    )


def _undefined(
    task: str, ref: PairedReference, other: str, step: int, why: str
) -> PairedDifference:
    minuend, subtrahend = ref.pair(other)
    return PairedDifference(
        task, ref.method, other, minuend, subtrahend, 0, None, None, None, False, why, step=step
    )


def paired_differences(
    samples: Samples,
    *,
    tasks: Sequence[str],
    methods: Sequence[str],
    seeds: Sequence[int],
    references: Sequence[PairedReference] = REFERENCES,
    step: int = 0,
    scale: float = 100.0,
    unit: str = "episode",
    confidence: float = CONFIDENCE,
    resamples: int = RESAMPLES,
    seed: int = SEED,
) -> tuple[list[PairedDifference], list[str]]:
    """Each reference's paired difference with every other method of `methods`, per task
    and on AVERAGE, with both bootstrap intervals (values × `scale`); and notes."""
    per: dict[tuple[str, str], dict[int, Sample]] = defaultdict(dict)
    for (t, m, s), sample in samples.items():
        per[(t, m)][s] = sample
    order = list(seeds) + sorted({s for (_, _, s) in samples} - set(seeds))
    out: list[PairedDifference] = []
    notes: list[str] = []
    for ref in references:
        if ref.method not in methods:
            notes.append(
                f"no paired differences to {ref.method}: the run has no {ref.method} evaluations"
            )
            continue
        for other in (m for m in methods if m != ref.method):
            minuend, subtrahend = ref.pair(other)
            data = tuple(
                _data_key(per[(t, m)], order) for t in tasks for m in (minuend, subtrahend)
            )
            key = (
                "pair",
                minuend,
                subtrahend,
                step,
                scale,
                unit,
                confidence,
                resamples,
                seed,
                tuple(tasks),
                tuple(order),
                data,
            )
            rows = _memo(
                key,
                partial(
                    _comparison,
                    per,
                    order,
                    tasks,
                    PairedReference(minuend, True),
                    subtrahend,
                    step,
                    scale,
                    unit,
                    confidence,
                    resamples,
                    seed,
                ),
            )
            # The same comparison in two tables (COLLAGE − BC): the same numbers.
            out += [replace(d, reference=ref.method, other=other) for d in rows]
    return out, notes


def _comparison(
    per: Mapping[tuple[str, str], Mapping[int, Sample]],
    order: Sequence[int],
    tasks: Sequence[str],
    ref: PairedReference,
    other: str,
    step: int,
    scale: float,
    unit: str,
    confidence: float,
    resamples: int,
    seed: int,
) -> list[PairedDifference]:
    """`ref.method − other` per task and on AVERAGE."""
    minuend, subtrahend = ref.pair(other)
    out: list[PairedDifference] = []
    reps: dict[str, _Replicates] = {}
    for t in tasks:
        diffs, why = _paired_seeds(
            per.get((t, minuend), {}), per.get((t, subtrahend), {}), order, unit
        )
        if diffs is None:
            out.append(_undefined(t, ref, other, step, why))
            continue
        pooled = np.concatenate(diffs)
        names = (t, minuend, subtrahend)
        reps[t] = _Replicates(
            pooled.size,
            len(diffs),
            float(pooled.mean()),
            bootstrap_means(pooled, resamples, _generator(seed, *names)),
            hierarchical_means(diffs, resamples, _generator(seed, *names)),
        )
        out.append(_row(t, ref, other, step, reps[t], scale, confidence))
    out.append(_average(tasks, ref, other, step, reps, out, scale, confidence))
    return out


# results.json is saved (so its statistics computed) after every evaluation stage, and
# one stage changes one record: comparisons and cells whose records did not change are
# looked up here by the content of their records (a bounded memo of small rows).
_MEMO: OrderedDict[tuple[Any, ...], Any] = OrderedDict()
_MEMO_SIZE = 4096


def _memo(key: tuple[Any, ...], compute: Callable[[], Any]) -> Any:
    if key in _MEMO:
        _MEMO.move_to_end(key)
        return _MEMO[key]
    value = _MEMO[key] = compute()
    while len(_MEMO) > _MEMO_SIZE:
        _MEMO.popitem(last=False)
    return value


def _data_key(samples: Mapping[int, Sample], order: Sequence[int]) -> tuple[Any, ...]:
    return tuple(
        (s, samples[s].units, samples[s].values.tobytes(), samples[s].missing)
        for s in order
        if s in samples
    )


def _average(
    tasks: Sequence[str],
    ref: PairedReference,
    other: str,
    step: int,
    reps: Mapping[str, _Replicates],
    rows: Sequence[PairedDifference],
    scale: float,
    confidence: float,
) -> PairedDifference:
    """The mean over tasks: replicate b averages every task's replicate b (each drawn
    within its task, independently: stratified by task)."""
    if len(tasks) == 1:
        return replace(rows[-1], task=AVERAGE)
    missing = [t for t in tasks if t not in reps]
    if missing:
        why = next(
            d.note
            for d in rows
            if d.task == missing[0]
            and d.other == other
            and d.reference == ref.method
            and d.step == step
        )
        return _undefined(AVERAGE, ref, other, step, f"not every task pairs ({missing[0]}: {why})")
    avg = _Replicates(
        sum(reps[t].units for t in tasks),
        min(reps[t].seeds for t in tasks),
        float(np.mean([reps[t].mean for t in tasks])),
        np.mean([reps[t].episodes for t in tasks], axis=0),
        np.mean([reps[t].hierarchical for t in tasks], axis=0),
    )
    return _row(AVERAGE, ref, other, step, avg, scale, confidence)


# --- over a run --------------------------------------------------------------------------------


def _successes(r: EvalRecord) -> int:
    """Successes of a record: counted when it has per-episode records (else from its rate)."""
    if r.successes:
        return int(sum(r.successes))
    return round(r.success_rate * r.episodes)


def _by_cell(records: Iterable[EvalRecord]) -> dict[tuple[str, str], dict[int, EvalRecord]]:
    per: dict[tuple[str, str], dict[int, EvalRecord]] = defaultdict(dict)
    for r in records:
        per[(r.method, r.task)][r.seed] = r
    return per


@dataclass(frozen=True)
class _Bootstrap:
    confidence: float
    resamples: int
    seed: int


def _seeds_interval(
    method: str,
    records: Sequence[Sequence[EvalRecord]],
    boot: _Bootstrap,
    reps: dict[tuple[EvalRecord, ...], np.ndarray],
) -> tuple[float | None, float | None]:
    """The seeds+episodes interval of a cell (records[i]: seed i's, one per task), drawn
    within each task (stratified) and averaged over tasks; None without per-episode
    records. `reps`: each task's replicates by its records, shared with the average."""
    if any(not r.successes for rs in records for r in rs):
        return None, None
    for j in range(len(records[0])):
        key = tuple(rs[j] for rs in records)
        if key not in reps:
            groups = [np.asarray(r.successes, dtype=np.float64) for r in key]
            rng = _generator(boot.seed, "cell", key[0].task, method)
            reps[key] = hierarchical_means(groups, boot.resamples, rng)
    mean = np.mean([reps[tuple(rs[j] for rs in records)] for j in range(len(records[0]))], axis=0)
    lo, hi = _percentile_interval(mean, boot.confidence)
    return 100 * lo, 100 * hi


def _cell(
    method: str,
    task: str,
    records: Sequence[Sequence[EvalRecord]],
    boot: _Bootstrap,
    step: int,
    reps: dict[tuple[EvalRecord, ...], np.ndarray],
) -> CellStats:
    """records[i]: the records of seed i (one per task averaged over)."""
    seeds = tuple(rs[0].seed for rs in records)
    per_seed = np.array([np.mean([r.success_rate for r in rs]) for rs in records])
    counts = {sum(r.episodes for r in rs) for rs in records}
    n = sum(r.episodes for rs in records for r in rs)
    k = sum(_successes(r) for rs in records for r in rs)
    lo, hi = wilson_interval(k, n, boot.confidence) if n else (0.0, 1.0)
    seeds_lo, seeds_hi = _seeds_interval(method, records, boot, reps) if n else (None, None)
    return CellStats(
        method=method,
        task=task,
        seeds=seeds,
        rollouts_per_seed=counts.pop() if len(counts) == 1 else None,
        n=n,
        successes=k,
        mean=100 * float(per_seed.mean()),
        std=100 * float(per_seed.std()),
        lo=100 * lo,
        hi=100 * hi,
        seeds_lo=seeds_lo,
        seeds_hi=seeds_hi,
        step=step,
    )


def _cells(
    results: RunRecords,
    records: Sequence[EvalRecord],
    methods: Sequence[str],
    boot: _Bootstrap,
    step: int,
) -> list[CellStats]:
    per = _by_cell(records)
    order = _seed_order(results)
    out: list[CellStats] = []
    for m in methods:
        mine = {t: [per[(m, t)][s] for s in sorted(per[(m, t)], key=order)] for t in results.tasks}
        key = (
            "cells",
            m,
            step,
            boot,
            tuple(results.tasks),
            tuple(results.seeds),
            tuple((t, tuple(mine[t])) for t in results.tasks),
        )
        out += _memo(key, partial(_method_cells, results, m, mine, boot, step))
    return out


def _method_cells(
    results: RunRecords,
    m: str,
    mine: Mapping[str, Sequence[EvalRecord]],
    boot: _Bootstrap,
    step: int,
) -> list[CellStats]:
    """One method's cells: per task (mine[task]: its records in seed order) and AVERAGE."""
    reps: dict[tuple[EvalRecord, ...], np.ndarray] = {}
    out = [_cell(m, t, [[r] for r in mine[t]], boot, step, reps) for t in results.tasks if mine[t]]
    if len(results.tasks) > 1:
        # The benchmark score of a seed: its mean over tasks, for seeds with every task.
        by_seed = {t: {r.seed: r for r in mine[t]} for t in results.tasks}
        seeds = [s for s in results.seeds if all(s in by_seed[t] for t in results.tasks)]
        if seeds:
            recs = [[by_seed[t][s] for t in results.tasks] for s in seeds]
            out.append(_cell(m, AVERAGE, recs, boot, step, reps))
    elif out:
        out.append(replace(out[-1], task=AVERAGE))
    return out


def _seed_order(results: RunRecords) -> Any:
    order = {s: i for i, s in enumerate(results.seeds)}
    return lambda s: (order.get(s, len(order)), s)


def _final_step(results: RunRecords) -> int:
    steps = {r.step for r in results.evaluations}
    return steps.pop() if len(steps) == 1 else 0


def single_modality_method(modality: str, methods: Sequence[str]) -> str | None:
    """The run's method that trains on `modality`'s retrieved set alone, if any."""
    for m in methods:
        meth = METHODS.get(m)
        if meth is not None and meth.single == modality:
            return m
    return None


def _spearman(
    results: RunRecords,
    cells: Sequence[CellStats],
    offline: Sequence[OfflineCell] = (),
    step: int = 0,
) -> list[WeightRank]:
    """Per task, the weights against the single-modality methods' success, or, where none
    of them has rollouts on the task, their held-out `RANK_OFFLINE` score."""
    out: list[WeightRank] = []
    methods = list(results.methods)
    for t in results.tasks:
        rows = [w for w in results.weights if w.task == t and w.method == WEIGHTED]
        if not rows:
            continue
        mods: list[str] = []
        for w in rows:
            mods += [m for m in w.weights if m not in mods]
        method_of = {mod: single_modality_method(mod, methods) for mod in mods}
        rates = {c.method: c.mean for c in cells if c.task == t}
        score = "success"
        if not any(method_of[mod] in rates for mod in mods):
            rates = {c.method: c.mean for c in offline if c.task == t and c.metric == RANK_OFFLINE}
            score = RANK_OFFLINE if rates else score
        names, weights, success = [], [], []
        for mod in mods:
            ws = [float(w.weights[mod]) for w in rows if mod in w.weights]
            if method_of[mod] not in rates or not np.all(np.isfinite(ws)):
                continue
            names.append(mod)
            weights.append(float(np.mean(ws)))
            success.append(rates[method_of[mod]])
        what = "success rates" if score == "success" else "held-out log-likelihoods"
        rho, why = spearman(weights, success, what)
        out.append(
            WeightRank(t, tuple(names), tuple(weights), tuple(success), rho, why, score, step)
        )
    return out


def _precision_ranks(results: RunRecords) -> list[PrecisionRank]:
    """Per task, COLLAGE's weights (mean over seeds) against the precision of the set of
    each weighted modality (the set named by the modality)."""
    out: list[PrecisionRank] = []
    for t in results.tasks:
        rows = [w for w in results.weights if w.task == t and w.method == WEIGHTED]
        sets = {p.retrieval: p for p in results.precision if p.task == t}
        if not rows or not sets:
            continue
        mods: list[str] = []
        for w in rows:
            mods += [m for m in w.weights if m not in mods]
        names, weights, precision = [], [], []
        for mod in mods:
            ws = [float(w.weights[mod]) for w in rows if mod in w.weights]
            p = sets.get(mod)
            if p is None or p.precision is None or not np.all(np.isfinite(ws)):
                continue
            names.append(mod)
            weights.append(float(np.mean(ws)))
            precision.append(p.precision)
        rho, why = spearman(weights, precision, "precisions", "a precision")
        out.append(PrecisionRank(t, tuple(names), tuple(weights), tuple(precision), rho, why))
    return out


def _curve(
    results: RunRecords, boot: _Bootstrap
) -> tuple[tuple[int, ...], list[CellStats], list[PairedDifference]]:
    """Every step's cells and differences to CURVE_REFERENCES: the final policies'
    records beside the snapshots' (`RunResults.curve`)."""
    if not results.curve:
        return (), [], []
    records = [*results.evaluations, *results.curve]
    steps = tuple(sorted({r.step for r in records}))
    cells: list[CellStats] = []
    diffs: list[PairedDifference] = []
    for step in steps:
        recs = [r for r in records if r.step == step]
        present = {r.method for r in recs}
        methods = [m for m in results.methods if m in present]
        cells += _cells(results, recs, methods, boot, step)
        diffs += paired_differences(
            samples_of(recs),
            tasks=results.tasks,
            methods=methods,
            seeds=results.seeds,
            references=CURVE_REFERENCES,
            step=step,
            confidence=boot.confidence,
            resamples=boot.resamples,
            seed=boot.seed,
        )[0]
    return steps, cells, diffs


def _hindsight_step(
    results: RunRecords, records: Sequence[EvalRecord], step: int, boot: _Bootstrap
) -> tuple[list[Hindsight], list[CellStats], list[PairedDifference], list[WeightRank]]:
    """At one step: each target's best single-modality method (the oracle's pick) and the
    one best on average, their cells, every weighted method − ORACLE and − BEST_SINGLE
    (paired by seed and episode: the oracle's episodes are its pick's), and ρ(weights,
    single-modality success)."""
    present = {r.method for r in records}
    # a name the registry does not know (a results.json of another version) is neither
    known = [METHODS[m] for m in results.methods if m in present and m in METHODS]
    singles = [m.name for m in known if m.single]
    weighted = [m.name for m in known if m.needs_weights]
    cells = _cells(results, records, singles, boot, step)  # what ρ reads
    ranks = _spearman(results, cells, step=step)
    if not singles or not weighted:
        return [], [], [], ranks
    mean = {(c.method, c.task): c.mean for c in cells}

    def best(task: str) -> str | None:  # ties: the first in the config's method order
        scored = [m for m in singles if (m, task) in mean]
        return max(scored, key=lambda m: mean[(m, task)]) if scored else None

    picks = {t: b for t in results.tasks if (b := best(t)) is not None}
    on_average = best(AVERAGE)
    lines = [Hindsight(t, step, b, tuple(singles)) for t, b in picks.items()]
    if on_average is not None:
        lines.append(Hindsight(AVERAGE, step, on_average, tuple(singles)))
    # Pseudo-methods: ORACLE takes each task's pick's records, BEST_SINGLE the on-average
    # one's; both are then cells and samples like any method's.
    pseudo = [replace(r, method=ORACLE) for r in records if r.method == picks.get(r.task, "")] + [
        replace(r, method=BEST_SINGLE) for r in records if r.method == on_average
    ]
    tasks = [t for t in results.tasks if t in picks]
    # the run seen through the tasks with a pick (RunResults is a dataclass)
    sub = replace(results, tasks=tasks) if tasks != list(results.tasks) else results  # type: ignore[type-var]
    pseudo_cells = _cells(sub, pseudo, [ORACLE, BEST_SINGLE], boot, step)
    samples = samples_of([*pseudo, *(r for r in records if r.method in weighted)])
    diffs: list[PairedDifference] = []
    for w in weighted:
        diffs += paired_differences(
            samples,
            tasks=tasks,
            methods=[w, ORACLE, BEST_SINGLE],
            seeds=results.seeds,
            references=(PairedReference(w, True),),
            step=step,
            confidence=boot.confidence,
            resamples=boot.resamples,
            seed=boot.seed,
        )[0]
    return lines, pseudo_cells, [d for d in diffs if d.other in (ORACLE, BEST_SINGLE)], ranks


def _hindsight(
    results: RunRecords, boot: _Bootstrap
) -> tuple[list[Hindsight], list[CellStats], list[PairedDifference], list[WeightRank]]:
    """_hindsight_step at every step with rollouts: the curve's snapshots and the final
    policies (their step), else the final policies alone."""
    records = [*results.evaluations, *results.curve]
    out: tuple[list[Any], ...] = ([], [], [], [])
    for step in sorted({r.step for r in records}):
        parts = _hindsight_step(results, [r for r in records if r.step == step], step, boot)
        for acc, part in zip(out, parts, strict=True):
            acc += part
    return out  # type: ignore[return-value]


def compute_statistics(
    results: RunRecords,
    *,
    confidence: float = CONFIDENCE,
    resamples: int = RESAMPLES,
    seed: int = SEED,
) -> Statistics:
    """Every statistic above for `results` (deterministic for a given `seed`)."""
    if resamples < 1:
        raise ValueError("compute_statistics: resamples must be >= 1")
    boot = _Bootstrap(confidence, resamples, seed)
    evaluated = {r.method for r in results.evaluations}
    methods = [m for m in results.methods if m in evaluated]
    step = _final_step(results)
    cells = _cells(results, results.evaluations, methods, boot, step)
    diffs, notes = paired_differences(
        samples_of(results.evaluations),
        tasks=results.tasks,
        methods=methods,
        seeds=results.seeds,
        step=step,
        confidence=confidence,
        resamples=resamples,
        seed=seed,
    )
    steps, curve, curve_diffs = _curve(results, boot)
    offline_cells, offline_diffs = _offline(results, boot)
    rankings, rank_diffs = _rankings(results, cells, offline_cells, boot, step)
    hindsight, hindsight_cells, hindsight_diffs, curve_ranks = _hindsight(results, boot)
    return Statistics(
        version=VERSION,
        confidence=confidence,
        std="population (ddof=0) over seeds",
        interval="Wilson score over all rollouts pooled over seeds",
        references=tuple(r.method for r in REFERENCES),
        bootstrap_resamples=resamples,
        bootstrap_seed=seed,
        hierarchical="seeds+episodes: training seeds resampled, then episodes within each "
        "drawn seed, within each task (stratified)",
        cells=tuple(cells),
        differences=tuple(diffs),
        spearman=tuple(_spearman(results, cells, offline_cells)),
        notes=tuple(notes),
        curve_steps=steps,
        curve=tuple(curve),
        curve_differences=tuple(curve_diffs),
        precision_ranks=tuple(_precision_ranks(results)),
        offline=tuple(offline_cells),
        offline_differences=tuple(offline_diffs),
        offline_validity=tuple(offline_validity(offline_cells, cells, boot)),
        rankings=tuple(rankings),
        ranking_differences=tuple(rank_diffs),
        hindsight=tuple(hindsight),
        hindsight_cells=tuple(hindsight_cells),
        hindsight_differences=tuple(hindsight_diffs),
        curve_spearman=tuple(curve_ranks),
    )


def offline_validity(
    offline: Sequence[OfflineCell], success: Sequence[CellStats], boot: _Bootstrap
) -> list[OfflineValidity]:
    """Per offline metric, ρ(offline mean, success rate) over method × task (not the
    average) with a bootstrap interval over those pairs (see OfflineValidity)."""
    rates = {(c.method, c.task): c.mean for c in success if c.task != AVERAGE}
    out = []
    for metric in OFFLINE_METRICS:
        pairs = [
            (c.mean, rates[(c.method, c.task)])
            for c in offline
            if c.metric == metric and c.task != AVERAGE and (c.method, c.task) in rates
        ]
        if not pairs:
            continue
        a, b = np.array(pairs).T
        rho, why = spearman(a, b, "success rates", "an offline score and a success rate")
        if rho is None:
            out.append(OfflineValidity(metric, len(pairs), None, None, None, why))
            continue
        rng = _generator(boot.seed, "offline-validity", metric)
        reps = []
        for _ in range(min(boot.resamples, 2000)):  # ranks per replicate: keep it cheap
            idx = rng.integers(0, len(pairs), len(pairs))
            r, _ = spearman(a[idx], b[idx])
            if r is not None:
                reps.append(r)
        lo, hi = _percentile_interval(np.asarray(reps), boot.confidence) if reps else (None, None)
        out.append(OfflineValidity(metric, len(pairs), rho, lo, hi))
    return out


OFFLINE_REFERENCES = (PairedReference("bc", ahead=False),)
# the offline score methods are ranked by without rollouts: the held-out log-likelihood
# of the next action (higher is better), the policies' own objective
RANK_OFFLINE = "log_likelihood"


def _offline_methods_tasks(results: RunRecords) -> tuple[list[str], list[str]]:
    return (
        [m for m in results.methods if any(r.method == m for r in results.offline)],
        [t for t in results.tasks if any(r.task == t for r in results.offline)],
    )


def offline_samples(results: RunRecords, metric: str) -> dict[tuple[str, str, int], Sample]:
    """Per (task, method, seed), `metric` of each held-out fold (the units), folds in order."""
    by: dict[tuple[str, str, int], list[Any]] = defaultdict(list)
    for r in sorted(results.offline, key=lambda r: r.fold):
        by[(r.task, r.method, r.seed)].append(r)
    return {
        k: Sample(np.asarray([getattr(r, metric) for r in v]), tuple(r.fold for r in v))
        for k, v in by.items()
    }


def _rankings(
    results: RunRecords,
    cells: Sequence[CellStats],
    offline: Sequence[OfflineCell],
    boot: _Bootstrap,
    step: int,
) -> tuple[list[Ranking], list[RankDifference]]:
    """Per task and on AVERAGE, the methods by rollout success (else by the held-out
    `RANK_OFFLINE`), and best − each other method, paired (see `Ranking`)."""
    several = len(results.seeds) > 1
    if cells:
        score, scale, unit = "success", 100.0, "episode"
        samples: Samples = samples_of(results.evaluations)
        methods = [m for m in results.methods if any(c.method == m for c in cells)]
        tasks = list(results.tasks)
        means = {
            (c.method, c.task): (
                c.mean,
                *((c.seeds_lo, c.seeds_hi) if several and c.seeds_lo is not None else (c.lo, c.hi)),
            )
            for c in cells
        }
        interval = "seeds+episodes" if several else "episodes"
    elif offline:
        score, scale, unit = RANK_OFFLINE, 1.0, "fold"
        samples = offline_samples(results, score)
        methods, tasks = _offline_methods_tasks(results)
        means = {(c.method, c.task): (c.mean, c.lo, c.hi) for c in offline if c.metric == score}
        interval = "seeds+folds" if several else "folds"
    else:
        return [], []
    columns = [t for t in (*tasks, AVERAGE) if any((m, t) in means for m in methods)]
    order = {
        t: sorted(
            (m for m in methods if (m, t) in means), key=lambda m, t=t: -means[(m, t)][0]
        )  # stable: ties in run order
        for t in columns
    }
    diffs: list[RankDifference] = []
    for best in dict.fromkeys(order[t][0] for t in columns):
        rows, _ = paired_differences(
            samples,
            tasks=tasks,
            methods=methods,
            seeds=results.seeds,
            references=(PairedReference(best, True),),
            step=step,
            scale=scale,
            unit=unit,
            confidence=boot.confidence,
            resamples=boot.resamples,
            seed=boot.seed,
        )
        diffs += [
            RankDifference(**asdict(d), score=score)
            for d in rows
            if d.task in order and order[d.task][0] == best
        ]
    out: list[Ranking] = []
    for t in columns:
        ranked = order[t]
        within, unpaired = [], []
        for m in ranked[1:]:
            d = next(d for d in diffs if d.task == t and d.other == m)
            if d.mean is None:
                unpaired.append(m)
            if d.mean is None or not d.deciding(several)[2]:
                within.append(m)
        out.append(
            Ranking(
                t,
                score,
                interval,
                tuple(ranked),
                tuple(means[(m, t)][0] for m in ranked),
                tuple(means[(m, t)][1] for m in ranked),
                tuple(means[(m, t)][2] for m in ranked),
                ranked[0],
                tuple(within),
                tuple(unpaired),
            )
        )
    return out, diffs


def _offline(
    results: RunRecords, boot: _Bootstrap
) -> tuple[list[OfflineCell], list[OfflineDifference]]:
    """Offline evaluation's cells and paired differences to BC, per metric: the units are
    the held-out folds (the same demonstration for every method), within training seeds."""
    if not results.offline:
        return [], []
    methods, tasks = _offline_methods_tasks(results)
    cells: list[OfflineCell] = []
    diffs: list[OfflineDifference] = []
    for metric in OFFLINE_METRICS:
        samples = offline_samples(results, metric)
        for m in methods:
            reps: list[np.ndarray] = []
            values: list[np.ndarray] = []
            units = 0
            for t in tasks:
                groups = [samples[(t, m, s)].values for s in results.seeds if (t, m, s) in samples]
                if not groups:
                    continue
                rng = _generator(boot.seed, "offline", metric, m, t)
                rep = hierarchical_means(groups, boot.resamples, rng)
                reps.append(rep)
                pooled = np.concatenate(groups)
                values.append(pooled)
                units += pooled.size
                lo, hi = _percentile_interval(rep, boot.confidence)
                cells.append(
                    OfflineCell(
                        m, t, metric, int(pooled.size), len(groups), float(pooled.mean()), lo, hi
                    )
                )
            if len(reps) == len(tasks) and reps:  # the average is stratified by task
                lo, hi = _percentile_interval(np.mean(reps, axis=0), boot.confidence)
                cells.append(
                    OfflineCell(
                        m,
                        AVERAGE,
                        metric,
                        units,
                        len(results.seeds),
                        float(np.mean([v.mean() for v in values])),
                        lo,
                        hi,
                    )
                )
        rows, _ = paired_differences(
            samples,
            tasks=tasks,
            methods=methods,
            seeds=results.seeds,
            references=OFFLINE_REFERENCES,
            scale=1.0,
            unit="fold",
            confidence=boot.confidence,
            resamples=boot.resamples,
            seed=boot.seed,
        )
        diffs += [OfflineDifference(**asdict(d), metric=metric) for d in rows]
    return cells, diffs
