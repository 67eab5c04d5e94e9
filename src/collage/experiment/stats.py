"""Statistics of a run's evaluations: intervals, paired differences, weight–success ranks.

Computed from `RunResults` alone (so from `results.json`, without the run's models), pure
numpy and deterministic: the bootstrap's generator is seeded from `seed` (recorded in the
output) and from the names of what it compares, so one comparison's interval does not
change when a method is added to or removed from the run.

- **cells** (per method × task, and the average over tasks): success rate (%) mean ±
  population std over seeds (ddof=0, as the paper's tables and the report's Table 1), and
  a Wilson score interval for the proportion of successes over all rollouts of all seeds
  pooled (n = seeds × rollouts). The average's interval pools the rollouts of every task,
  which for equal rollouts per task is conservative for the mean of the task rates (the
  binomial variance of the pooled rate is at least the stratified one).
- **differences**: COLLAGE − each other method, in percentage points, paired by
  (training seed, episode): episode e of every method and seed starts from the same
  simulator state. Percentile bootstrap over the paired units within each task; for the
  average, each replicate resamples every task's units and averages the task means.
- **spearman**: per task, Spearman's ρ between COLLAGE's modality weights and the success
  rates of the single-modality methods (average ranks for ties); undefined (None), not 0,
  when fewer than 3 modalities pair up or either side is constant.

The intervals describe the rollout noise of the policies this run trained; with a few
training seeds they say little about what another training seed would give (the std over
seeds is the only view of that).
"""

from __future__ import annotations

import zlib
from collections import defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, replace
from statistics import NormalDist
from typing import Any

import numpy as np

from collage.experiment.methods import METHODS
from collage.experiment.results import EvalRecord, RunResults

VERSION = 1
AVERAGE = "Avg."  # the `task` of the average over tasks (the report's last column)
REFERENCE = "collage"
CONFIDENCE = 0.95
RESAMPLES = 10_000
SEED = 0


@dataclass(frozen=True)
class CellStats:
    """One method on one task (or on AVERAGE). Rates in percent."""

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


@dataclass(frozen=True)
class PairedDifference:
    """COLLAGE − `baseline` on one task (or AVERAGE), percentage points, bootstrap CI."""

    task: str
    baseline: str
    units: int  # paired (seed, episode) units (summed over tasks for AVERAGE)
    mean: float | None
    lo: float | None
    hi: float | None
    excludes_zero: bool
    note: str = ""


@dataclass(frozen=True)
class WeightRank:
    """Spearman ρ between COLLAGE's weights and single-modality success on one task."""

    task: str
    modalities: tuple[str, ...]
    weights: tuple[float, ...]
    success: tuple[float, ...]  # percent, mean over seeds of the method of that modality
    rho: float | None
    note: str = ""


@dataclass(frozen=True)
class Statistics:
    version: int
    confidence: float
    std: str
    interval: str
    reference: str
    bootstrap_resamples: int
    bootstrap_seed: int
    cells: tuple[CellStats, ...] = ()
    differences: tuple[PairedDifference, ...] = ()
    spearman: tuple[WeightRank, ...] = ()
    notes: tuple[str, ...] = ()

    def cell(self, method: str, task: str) -> CellStats | None:
        return next((c for c in self.cells if c.method == method and c.task == task), None)

    def difference(self, baseline: str, task: str) -> PairedDifference | None:
        return next(
            (d for d in self.differences if d.baseline == baseline and d.task == task), None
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
                "cells": rows(CellStats, raw.get("cells", [])),
                "differences": rows(PairedDifference, raw.get("differences", [])),
                "spearman": rows(WeightRank, raw.get("spearman", [])),
                "notes": tuple(raw.get("notes", [])),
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


def spearman(a: Sequence[float], b: Sequence[float]) -> tuple[float | None, str]:
    """(ρ, why undefined): Pearson correlation of average ranks; None when undefined."""
    if len(a) != len(b):
        raise ValueError("spearman: sequences of different lengths")
    if len(a) < 3:
        n = len(a)
        return (
            None,
            f"undefined: {n} modalit{'y' if n == 1 else 'ies'} with a single-modality "
            "result (needs 3)",
        )
    ra, rb = average_ranks(a), average_ranks(b)
    for name, r in (("weights", ra), ("success rates", rb)):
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
    distinct, counts = np.unique(values, return_counts=True)
    draws = rng.multinomial(values.size, counts / values.size, size=resamples)
    return draws @ distinct / values.size


def _percentile_interval(reps: np.ndarray, confidence: float) -> tuple[float, float]:
    alpha = (1 - confidence) / 2
    lo, hi = np.quantile(reps, [alpha, 1 - alpha])
    return float(lo), float(hi)


# --- over a run --------------------------------------------------------------------------------


def _successes(r: EvalRecord) -> int:
    """Successes of a record: counted when it has per-episode records (else from its rate)."""
    if r.successes:
        return int(sum(r.successes))
    return round(r.success_rate * r.episodes)


def _by_cell(results: RunResults) -> dict[tuple[str, str], dict[int, EvalRecord]]:
    per: dict[tuple[str, str], dict[int, EvalRecord]] = defaultdict(dict)
    for r in results.evaluations:
        per[(r.method, r.task)][r.seed] = r
    return per


def _cell(
    method: str, task: str, records: Sequence[Sequence[EvalRecord]], confidence: float
) -> CellStats:
    """records[i]: the records of seed i (one per task averaged over)."""
    seeds = tuple(rs[0].seed for rs in records)
    per_seed = np.array([np.mean([r.success_rate for r in rs]) for rs in records])
    counts = {sum(r.episodes for r in rs) for rs in records}
    n = sum(r.episodes for rs in records for r in rs)
    k = sum(_successes(r) for rs in records for r in rs)
    lo, hi = wilson_interval(k, n, confidence) if n else (0.0, 1.0)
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
    )


def _cells(results: RunResults, methods: Sequence[str], confidence: float) -> list[CellStats]:
    per = _by_cell(results)
    out: list[CellStats] = []
    for m in methods:
        for t in results.tasks:
            recs = [per[(m, t)][s] for s in sorted(per[(m, t)], key=_seed_order(results))]
            if recs:
                out.append(_cell(m, t, [[r] for r in recs], confidence))
        if len(results.tasks) > 1:
            # The benchmark score of a seed: its mean over tasks, for seeds with every task.
            seeds = [s for s in results.seeds if all(s in per[(m, t)] for t in results.tasks)]
            if seeds:
                recs2 = [[per[(m, t)][s] for t in results.tasks] for s in seeds]
                out.append(_cell(m, AVERAGE, recs2, confidence))
        elif out and out[-1].method == m:
            out.append(replace(out[-1], task=AVERAGE))
    return out


def _seed_order(results: RunResults) -> Any:
    order = {s: i for i, s in enumerate(results.seeds)}
    return lambda s: (order.get(s, len(order)), s)


def _paired_units(
    a: Mapping[int, EvalRecord], b: Mapping[int, EvalRecord], order: Any
) -> tuple[np.ndarray | None, str]:
    """Per-unit differences a − b over the (seed, episode) units both have, or a reason."""
    diffs: list[np.ndarray] = []
    for s in sorted(set(a) & set(b), key=order):
        ra, rb = a[s], b[s]
        if not ra.successes or not rb.successes:
            return None, "no per-episode records (results.json from an older collage)"
        if ra.start_seeds and rb.start_seeds and ra.start_seeds != rb.start_seeds:
            return None, f"seed {s}: the two methods' episodes started from different states"
        if len(ra.successes) != len(rb.successes):
            return None, f"seed {s}: the two methods ran different numbers of episodes"
        diffs.append(
            np.asarray(ra.successes, dtype=np.float64) - np.asarray(rb.successes, dtype=np.float64)
        )
    if not diffs:
        return None, "no training seed evaluated for both"
    return np.concatenate(diffs), ""


def _differences(
    results: RunResults, methods: Sequence[str], confidence: float, resamples: int, seed: int
) -> tuple[list[PairedDifference], list[str]]:
    if REFERENCE not in methods:
        return [], [f"no paired differences: the run has no {REFERENCE} evaluations"]
    per = _by_cell(results)
    order = _seed_order(results)
    out: list[PairedDifference] = []
    for base in methods:
        if base == REFERENCE:
            continue
        units: dict[str, np.ndarray] = {}
        replicates: dict[str, np.ndarray] = {}
        reasons: dict[str, str] = {}
        for t in results.tasks:
            d, why = _paired_units(per[(REFERENCE, t)], per[(base, t)], order)
            if d is None:
                reasons[t] = why
                out.append(PairedDifference(t, base, 0, None, None, None, False, why))
                continue
            units[t] = d
            replicates[t] = bootstrap_means(d, resamples, _generator(seed, t, base))
            out.append(_difference(t, base, d.size, float(d.mean()), replicates[t], confidence))
        if len(results.tasks) > 1:
            if reasons:
                t, why = next(iter(reasons.items()))
                out.append(
                    PairedDifference(
                        AVERAGE,
                        base,
                        0,
                        None,
                        None,
                        None,
                        False,
                        f"not every task pairs ({t}: {why})",
                    )
                )
                continue
            # Replicate b of the average: the mean of every task's replicate b, each drawn
            # within its task (independently, so the tasks' own replicates serve).
            reps = np.mean([replicates[t] for t in results.tasks], axis=0)
            mean = float(np.mean([units[t].mean() for t in results.tasks]))
            total = sum(u.size for u in units.values())
            out.append(_difference(AVERAGE, base, total, mean, reps, confidence))
        elif out and out[-1].baseline == base:
            out.append(replace(out[-1], task=AVERAGE))
    return out, []


def _difference(
    task: str, base: str, units: int, mean: float, reps: np.ndarray, confidence: float
) -> PairedDifference:
    lo, hi = _percentile_interval(reps, confidence)
    return PairedDifference(task, base, units, 100 * mean, 100 * lo, 100 * hi, lo > 0 or hi < 0)


def single_modality_method(modality: str, methods: Sequence[str]) -> str | None:
    """The run's method that trains on `modality`'s retrieved set alone, if any."""
    for m in methods:
        meth = METHODS.get(m)
        if meth is not None and meth.single == modality:
            return m
    return None


def _spearman(results: RunResults, cells: Sequence[CellStats]) -> list[WeightRank]:
    out: list[WeightRank] = []
    methods = list(results.methods)
    for t in results.tasks:
        rows = [w for w in results.weights if w.task == t and w.method == REFERENCE]
        if not rows:
            continue
        mods: list[str] = []
        for w in rows:
            mods += [m for m in w.weights if m not in mods]
        names, weights, success = [], [], []
        for mod in mods:
            method = single_modality_method(mod, methods)
            cell = next((c for c in cells if c.method == method and c.task == t), None)
            ws = [float(w.weights[mod]) for w in rows if mod in w.weights]
            if cell is None or not np.all(np.isfinite(ws)):
                continue
            names.append(mod)
            weights.append(float(np.mean(ws)))
            success.append(cell.mean)
        rho, why = spearman(weights, success)
        out.append(WeightRank(t, tuple(names), tuple(weights), tuple(success), rho, why))
    return out


def compute_statistics(
    results: RunResults,
    *,
    confidence: float = CONFIDENCE,
    resamples: int = RESAMPLES,
    seed: int = SEED,
) -> Statistics:
    """Every statistic above for `results` (deterministic for a given `seed`)."""
    if resamples < 1:
        raise ValueError("compute_statistics: resamples must be >= 1")
    evaluated = {r.method for r in results.evaluations}
    methods = [m for m in results.methods if m in evaluated]
    cells = _cells(results, methods, confidence)
    diffs, notes = _differences(results, methods, confidence, resamples, seed)
    return Statistics(
        version=VERSION,
        confidence=confidence,
        std="population (ddof=0) over seeds",
        interval="Wilson score over all rollouts pooled over seeds",
        reference=REFERENCE,
        bootstrap_resamples=resamples,
        bootstrap_seed=seed,
        cells=tuple(cells),
        differences=tuple(diffs),
        spearman=tuple(_spearman(results, cells)),
        notes=tuple(notes),
    )
