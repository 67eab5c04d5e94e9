"""Statistics of a run: Wilson intervals, paired bootstrap differences, Spearman ranks."""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest

from collage.experiment.results import EvalRecord, RunResults, TaskWeights
from collage.experiment.stats import (
    _MEMO,
    AVERAGE,
    BEST_SINGLE,
    ORACLE,
    VERSION,
    Sample,
    Statistics,
    average_ranks,
    bootstrap_means,
    compute_statistics,
    hierarchical_means,
    paired_differences,
    spearman,
    wilson_interval,
    z_value,
)

Z = 1.959963984540054  # the standard normal's 97.5% quantile


def record(task: str, method: str, seed: int, successes: Sequence[int | bool]) -> EvalRecord:
    """A record whose episode e started from simulator seed 1000 + e (as every method's)."""
    s = tuple(bool(x) for x in successes)
    return EvalRecord(
        task, method, seed, sum(s) / len(s), len(s), s, tuple(1000 + e for e in range(len(s)))
    )


def run(
    evaluations: list[EvalRecord],
    *,
    tasks: Sequence[str] = ("door-lock",),
    methods: Sequence[str] = ("bc", "collage"),
    seeds: Sequence[int] = (0,),
    weights: Sequence[TaskWeights] = (),
) -> RunResults:
    return RunResults(
        name="stats",
        config_text="",
        config={},
        versions={},
        tasks=list(tasks),
        methods=list(methods),
        seeds=list(seeds),
        evaluations=evaluations,
        weights=list(weights),
    )


# --- Wilson ----------------------------------------------------------------------------------


def test_z_value_is_the_normal_quantile() -> None:
    assert z_value(0.95) == pytest.approx(Z, abs=1e-12)


def test_wilson_interval_hand_checked() -> None:
    z2 = Z * Z
    # 0 of 20: lo = 0, hi = z² / (n + z²) = 3.841459 / 23.841459.
    assert wilson_interval(0, 20) == pytest.approx((0.0, z2 / (20 + z2)), abs=1e-12)
    assert wilson_interval(0, 20)[1] == pytest.approx(0.161125, abs=1e-6)
    # 20 of 20: lo = n / (n + z²), hi = 1.
    assert wilson_interval(20, 20) == pytest.approx((20 / (20 + z2), 1.0), abs=1e-12)
    # 10 of 20: centre 1/2, half-width z / (1 + z²/n) * sqrt(1/(4n) + z²/(4n²))
    #   = 1.959964 / 1.192073 * sqrt(0.0125 + 0.0024009) = 0.200706.
    lo, hi = wilson_interval(10, 20)
    assert (lo, hi) == pytest.approx((0.299298, 0.700702), abs=1e-6)
    assert lo + hi == pytest.approx(1.0)
    # 1 of 10 (a textbook value: 0.0179 to 0.4042) and 16 of 20 (0.5840 to 0.9193).
    assert wilson_interval(1, 10) == pytest.approx((0.017876, 0.404150), abs=1e-6)
    assert wilson_interval(16, 20) == pytest.approx((0.583983, 0.919342), abs=1e-6)


def test_wilson_interval_refuses_impossible_counts() -> None:
    with pytest.raises(ValueError):
        wilson_interval(0, 0)
    with pytest.raises(ValueError):
        wilson_interval(21, 20)


# --- Spearman --------------------------------------------------------------------------------


def test_average_ranks_share_ties() -> None:
    np.testing.assert_array_equal(average_ranks([10, 5, 10, 7]), [3.5, 1, 3.5, 2])
    np.testing.assert_array_equal(average_ranks([2, 2, 2]), [2, 2, 2])


def test_spearman_with_ties_uses_average_ranks() -> None:
    # ranks (1, 2.5, 2.5, 4) against (1, 2, 3, 4): centred dot 4.5 / sqrt(4.5 * 5).
    rho, why = spearman([1, 2, 2, 3], [1, 2, 3, 4])
    assert rho == pytest.approx(4.5 / math.sqrt(22.5)) and why == ""
    # weights (0.5, 0.3, 0.1, 0.1) → ranks (4, 3, 1.5, 1.5); success (20, 55, 40, 40) →
    # ranks (1, 4, 2.5, 2.5): centred (1.5, .5, -1, -1)·(-1.5, 1.5, 0, 0) = -1.5;
    # norms² 4.5 and 4.5 → ρ = -1/3.
    assert spearman([0.5, 0.3, 0.1, 0.1], [20, 55, 40, 40])[0] == pytest.approx(-1 / 3)
    assert spearman([0.4, 0.3, 0.2, 0.1], [9, 8, 7, 6])[0] == pytest.approx(1.0)
    assert spearman([0.4, 0.3, 0.2, 0.1], [6, 7, 8, 9])[0] == pytest.approx(-1.0)


def test_spearman_undefined_is_none_not_zero() -> None:
    rho, why = spearman([0.25] * 4, [10, 20, 30, 40])
    assert rho is None and "weights are all equal" in why
    rho, why = spearman([0.1, 0.2, 0.3, 0.4], [50, 50, 50, 50])
    assert rho is None and "success rates are all equal" in why
    rho, why = spearman([0.3, 0.7], [10, 20])
    assert rho is None and "(needs 3)" in why


# --- bootstrap -------------------------------------------------------------------------------


def test_bootstrap_means_have_the_resampling_distribution() -> None:
    values = np.array([1.0] * 30 + [0.0] * 100 + [-1.0] * 20)
    reps = bootstrap_means(values, 10_000, np.random.default_rng(0))
    assert reps.shape == (10_000,)
    assert reps.mean() == pytest.approx(values.mean(), abs=0.002)
    # the std of a resampled mean is the population std over sqrt(n)
    assert reps.std() == pytest.approx(values.std() / math.sqrt(values.size), rel=0.03)
    # every replicate is a mean of n resampled units: a multiple of 1/n
    np.testing.assert_allclose(reps * values.size, np.round(reps * values.size), atol=1e-9)


def _two_methods(
    collage: Sequence[Sequence[int]], bc: Sequence[Sequence[int]], task: str = "door-lock"
) -> list[EvalRecord]:
    return [record(task, "collage", s, x) for s, x in enumerate(collage)] + [
        record(task, "bc", s, x) for s, x in enumerate(bc)
    ]


def test_clearly_positive_paired_difference_excludes_zero() -> None:
    good = [1] * 18 + [0] * 2
    bad = [0] * 18 + [1] * 2
    stats = compute_statistics(run(_two_methods([good, good], [bad, bad]), seeds=(0, 1)))
    d = stats.difference("bc", "door-lock")
    assert d is not None and d.units == 40
    assert d.mean == pytest.approx(80.0)  # 90% − 10%
    assert d.lo is not None and d.hi is not None and 0 < d.lo < 80 < d.hi <= 100
    assert d.excludes_zero
    avg = stats.difference("bc", AVERAGE)  # one task: the average is that task
    assert avg is not None and (avg.mean, avg.lo, avg.hi) == (d.mean, d.lo, d.hi)


def test_identical_records_give_a_zero_interval() -> None:
    x = [1, 0, 1, 1, 0, 0, 1, 0, 1, 1]
    stats = compute_statistics(run(_two_methods([x, x[::-1]], [x, x[::-1]]), seeds=(0, 1)))
    d = stats.difference("bc", "door-lock")
    assert d is not None and (d.mean, d.lo, d.hi) == (0.0, 0.0, 0.0)
    assert not d.excludes_zero


def test_pairing_is_by_episode_not_by_rate() -> None:
    # Same success rate (50%), but the two methods succeed on different episodes: the
    # paired differences are ±1, the mean 0 and the interval wide, with 0 inside.
    a = [1, 0] * 10
    b = [0, 1] * 10
    d = compute_statistics(run(_two_methods([a], [b]))).difference("bc", "door-lock")
    assert d is not None and d.mean == 0.0
    assert d.lo is not None and d.hi is not None and d.lo < -10 and d.hi > 10
    assert not d.excludes_zero


def test_average_difference_resamples_within_each_task() -> None:
    tasks = ("door-lock", "door-unlock")
    evals = _two_methods([[1] * 10], [[0] * 10], tasks[0]) + _two_methods(
        [[1, 0] * 5], [[1, 0] * 5], tasks[1]
    )
    stats = compute_statistics(run(evals, tasks=tasks))
    lock, unlock = (stats.difference("bc", t) for t in tasks)
    assert lock is not None and (lock.mean, lock.lo, lock.hi) == (100.0, 100.0, 100.0)
    assert unlock is not None and (unlock.mean, unlock.lo, unlock.hi) == (0.0, 0.0, 0.0)
    avg = stats.difference("bc", AVERAGE)
    # Each replicate: (100 + 0) / 2; resampling within tasks keeps each task's units.
    assert avg is not None and (avg.mean, avg.lo, avg.hi) == (50.0, 50.0, 50.0)
    assert avg.units == 20 and avg.excludes_zero


def test_statistics_are_deterministic_and_independent_of_other_methods() -> None:
    rng = np.random.default_rng(3)
    evals = [
        record("door-lock", m, s, rng.random(20) < p)
        for m, p in (("bc", 0.4), ("collage", 0.6), ("visual", 0.5))
        for s in (0, 1, 2)
    ]
    full = run(evals, methods=("bc", "visual", "collage"), seeds=(0, 1, 2))
    one = compute_statistics(full)
    _MEMO.clear()  # computed afresh, not looked up
    two = compute_statistics(full)
    assert one == two and one.bootstrap_seed == 0 and one.bootstrap_resamples == 10_000
    without = run([r for r in evals if r.method != "visual"], seeds=(0, 1, 2))
    assert compute_statistics(without).difference("bc", "door-lock") == one.difference(
        "bc", "door-lock"
    )
    base, other = one.difference("bc", "door-lock"), compute_statistics(full, seed=1)
    reseeded = other.difference("bc", "door-lock")
    assert base is not None and reseeded is not None and reseeded.mean == base.mean
    assert other.bootstrap_seed == 1


def test_different_start_states_are_not_paired() -> None:
    c = record("door-lock", "collage", 0, [1] * 5)
    b = record("door-lock", "bc", 0, [0] * 5)
    b = EvalRecord(
        b.task,
        b.method,
        b.seed,
        b.success_rate,
        b.episodes,
        b.successes,
        tuple(2000 + e for e in range(5)),
    )
    d = compute_statistics(run([c, b])).difference("bc", "door-lock")
    assert d is not None and d.mean is None and "different start states" in d.note


def test_no_collage_no_differences() -> None:
    stats = compute_statistics(run([record("door-lock", "bc", 0, [1, 0])], methods=("bc",)))
    assert stats.differences == () and "no collage" in stats.notes[0]


# --- cells -----------------------------------------------------------------------------------


def test_cells_mean_population_std_and_pooled_wilson() -> None:
    tasks = ("door-lock", "door-unlock")
    evals = [
        record("door-lock", "bc", 0, [1] * 2 + [0] * 8),  # 20%
        record("door-lock", "bc", 1, [1] * 4 + [0] * 6),  # 40%
        record("door-unlock", "bc", 0, [1] * 6 + [0] * 4),  # 60%
        record("door-unlock", "bc", 1, [1] * 6 + [0] * 4),  # 60%
    ]
    stats = compute_statistics(run(evals, tasks=tasks, methods=("bc",), seeds=(0, 1)))
    c = stats.cell("bc", "door-lock")
    assert c is not None and c.seeds == (0, 1) and c.rollouts_per_seed == 10 and c.n == 20
    assert c.successes == 6 and c.mean == pytest.approx(30.0)
    assert c.std == pytest.approx(10.0)  # population std of (20, 40)
    assert (c.lo, c.hi) == pytest.approx(tuple(100 * x for x in wilson_interval(6, 20)))
    avg = stats.cell("bc", AVERAGE)
    # seed 0: (20 + 60) / 2 = 40, seed 1: (40 + 60) / 2 = 50 → 45 ± 5; 18 of 40 pooled.
    assert avg is not None and avg.mean == pytest.approx(45.0) and avg.std == pytest.approx(5.0)
    assert avg.n == 40 and avg.successes == 18 and avg.rollouts_per_seed == 20
    assert (avg.lo, avg.hi) == pytest.approx(tuple(100 * x for x in wilson_interval(18, 40)))


def test_cells_of_records_without_per_episode_successes() -> None:
    old = EvalRecord("door-lock", "bc", 0, 0.35, 20)  # as an older results.json has it
    c = compute_statistics(run([old], methods=("bc",))).cell("bc", "door-lock")
    assert c is not None and c.successes == 7 and c.n == 20 and c.std == 0.0
    assert (c.lo, c.hi) == pytest.approx(tuple(100 * x for x in wilson_interval(7, 20)))


# --- Spearman over a run ---------------------------------------------------------------------


def test_weight_ranks_pair_modalities_with_their_single_modality_methods() -> None:
    rates = {"visual": 0.2, "motion": 0.8, "shape": 0.5, "language": 0.5, "na-fusion": 0.9}
    evals = [
        record("door-lock", m, 0, [1] * round(10 * p) + [0] * round(10 - 10 * p))
        for m, p in rates.items()
    ]
    w = TaskWeights("door-lock", 0, {"visual": 0.1, "motion": 0.5, "shape": 0.3, "language": 0.1})
    stats = compute_statistics(run(evals, methods=(*rates, "collage"), weights=[w]))
    (rank,) = stats.spearman
    assert rank.modalities == ("visual", "motion", "shape", "language")
    assert rank.weights == (0.1, 0.5, 0.3, 0.1)
    assert rank.success == pytest.approx((20.0, 80.0, 50.0, 50.0))
    # weight ranks (1.5, 4, 3, 1.5), success ranks (1, 4, 2.5, 2.5)
    assert rank.rho == pytest.approx(spearman([1.5, 4, 3, 1.5], [1, 4, 2.5, 2.5])[0])
    # centred (-1, 1.5, .5, -1)·(-1.5, 1.5, 0, 0) = 3.75 over norms² 4.5 and 4.5
    assert rank.rho == pytest.approx(3.75 / 4.5)


def test_weight_ranks_undefined_with_two_single_modality_methods() -> None:
    evals = [record("door-lock", m, 0, [1, 0]) for m in ("visual", "motion")]
    w = TaskWeights("door-lock", 0, {"visual": 0.6, "motion": 0.2, "shape": 0.1, "language": 0.1})
    (rank,) = compute_statistics(run(evals, methods=("visual", "motion"), weights=[w])).spearman
    assert rank.modalities == ("visual", "motion") and rank.rho is None
    assert "(needs 3)" in rank.note


# --- results.json ----------------------------------------------------------------------------


def test_statistics_roundtrip_through_results_json(tmp_path: Path) -> None:
    evals = _two_methods([[1, 1, 0, 1], [1, 0, 0, 1]], [[0, 1, 0, 0], [0, 0, 0, 1]])
    results = run(evals, seeds=(0, 1))
    results.save(tmp_path)
    raw = json.loads((tmp_path / "results.json").read_text())
    assert raw["statistics"]["version"] == VERSION and raw["statistics"]["bootstrap_seed"] == 0
    assert raw["evaluations"][0]["successes"] == [True, True, False, True]
    assert raw["evaluations"][0]["start_seeds"] == [1000, 1001, 1002, 1003]
    loaded = RunResults.load(tmp_path)
    assert loaded.evaluations == evals
    assert loaded.statistics == compute_statistics(results) == results.statistics
    assert Statistics.from_dict(raw["statistics"]) == loaded.statistics


def test_old_results_json_loads_without_per_episode_records(tmp_path: Path) -> None:
    raw = dataclasses.asdict(run([]))
    raw.pop("statistics")
    raw["evaluations"] = [
        {"task": "door-lock", "method": "bc", "seed": 0, "success_rate": 0.5, "episodes": 20}
    ]
    (tmp_path / "results.json").write_text(json.dumps(raw))
    loaded = RunResults.load(tmp_path)
    assert loaded.statistics is None
    assert loaded.evaluations == [EvalRecord("door-lock", "bc", 0, 0.5, 20)]


def test_eval_record_from_an_eval_json() -> None:
    doc = {
        "task": "door-lock",
        "instruction": "lock the door",
        "success_rate": 2 / 3,
        "episodes": [  # in the order the workers finished them
            {"episode": 2, "seed": 7002, "success": True, "steps": 80},
            {"episode": 0, "seed": 7000, "success": False, "steps": 150},
            {"episode": 1, "seed": 7001, "success": True, "steps": 95},
        ],
        "video_path": None,
    }
    r = EvalRecord.from_eval("door-lock", "bc", 4, doc)
    assert r == EvalRecord("door-lock", "bc", 4, 2 / 3, 3, (False, True, True), (7000, 7001, 7002))


def test_eval_record_refuses_records_that_disagree() -> None:
    with pytest.raises(ValueError, match="per-episode records for 3 episodes"):
        EvalRecord("door-lock", "bc", 0, 0.5, 3, (True, False))


def test_statistics_of_another_version_are_recomputed_and_malformed_ones_refused(
    tmp_path: Path,
) -> None:
    from collage.errors import UserError

    results = run(_two_methods([[1, 0, 1]], [[0, 0, 1]]))
    results.save(tmp_path)
    path = tmp_path / "results.json"
    raw = json.loads(path.read_text())
    raw["statistics"]["version"] = 0
    path.write_text(json.dumps(raw))
    assert RunResults.load(tmp_path).statistics is None  # the report computes them anew
    raw["statistics"] = {"version": VERSION, "cells": [{"method": "bc"}]}
    path.write_text(json.dumps(raw))
    with pytest.raises(UserError, match="not a valid results file"):
        RunResults.load(tmp_path)


# --- seeds+episodes (hierarchical) bootstrap -------------------------------------------------


def test_hierarchical_with_one_seed_is_the_episode_bootstrap() -> None:
    values = np.array([1.0] * 7 + [0.0] * 10 + [-1.0] * 3)
    one = hierarchical_means([values], 2000, np.random.default_rng(5))
    np.testing.assert_array_equal(one, bootstrap_means(values, 2000, np.random.default_rng(5)))
    # and in a run: one training seed, both intervals are the same numbers
    good, bad = [1] * 15 + [0] * 5, [1] * 5 + [0] * 15
    d = compute_statistics(run(_two_methods([good], [bad]))).difference("bc", "door-lock")
    assert d is not None and d.seeds == 1 and (d.seeds_lo, d.seeds_hi) == (d.lo, d.hi)
    c = compute_statistics(run(_two_methods([good], [bad]))).cell("collage", "door-lock")
    assert c is not None and c.seeds_lo is not None and c.seeds_hi is not None


def test_hierarchical_matches_index_resampling_and_its_closed_form_variance() -> None:
    rng = np.random.default_rng(11)
    groups = [(rng.random(12) < p).astype(float) for p in (0.1, 0.5, 0.9, 0.3)]
    reps = hierarchical_means(groups, 40_000, np.random.default_rng(0))
    # direct: draw 4 seed indices, then 12 episode indices within each drawn seed
    direct = np.random.default_rng(1)
    g = np.stack(groups)
    seeds = direct.integers(0, 4, size=(40_000, 4))
    eps = direct.integers(0, 12, size=(40_000, 4, 12))
    naive = g[seeds[..., None], eps].mean(axis=(1, 2))
    # Var = (var of seed means + mean within-seed var / n) / seeds (population variances)
    means = g.mean(axis=1)
    var = (means.var() + np.mean(g.var(axis=1)) / 12) / 4
    for r in (reps, naive):
        assert r.mean() == pytest.approx(g.mean(), abs=0.003)
        assert r.var() == pytest.approx(var, rel=0.04)
    # one unit per seed: rliable's stratified bootstrap over runs (runs only)
    runs = [np.array([x]) for x in (0.2, 0.4, 0.9)]
    r1 = hierarchical_means(runs, 40_000, np.random.default_rng(2))
    assert r1.var() == pytest.approx(np.var([0.2, 0.4, 0.9]) / 3, rel=0.04)


def test_seeds_that_differ_widen_the_hierarchical_interval() -> None:
    # 8 seeds: COLLAGE either solves the task or fails it, per training seed; BC is steady.
    collage = [[1] * 20 if s % 2 else [0] * 20 for s in range(8)]
    bc = [[1, 0] * 10 for _ in range(8)]
    stats = compute_statistics(run(_two_methods(collage, bc), seeds=tuple(range(8))))
    d = stats.difference("bc", "door-lock")
    assert d is not None and d.seeds == 8 and d.units == 160
    assert d.lo is not None and d.hi is not None
    assert d.seeds_lo is not None and d.seeds_hi is not None
    assert d.seeds_hi - d.seeds_lo > 2 * (d.hi - d.lo)
    c = stats.cell("collage", "door-lock")
    assert c is not None and c.seeds_lo is not None and c.seeds_hi is not None
    assert c.seeds_hi - c.seeds_lo > 2 * (c.hi - c.lo)  # wider than the pooled Wilson
    _MEMO.clear()  # deterministic given the seed, computed afresh
    assert compute_statistics(run(_two_methods(collage, bc), seeds=tuple(range(8)))) == stats
    other = compute_statistics(run(_two_methods(collage, bc), seeds=tuple(range(8))), seed=7)
    moved = other.difference("bc", "door-lock")
    assert moved is not None and moved.mean == d.mean and moved.seeds_lo is not None


def test_seeds_that_agree_keep_the_hierarchical_interval_near_the_episode_one() -> None:
    x = [1] * 12 + [0] * 8
    y = [1] * 4 + [0] * 16
    stats = compute_statistics(run(_two_methods([x] * 6, [y] * 6), seeds=tuple(range(6))))
    d = stats.difference("bc", "door-lock")
    assert d is not None and d.lo is not None and d.hi is not None
    assert d.seeds_lo is not None and d.seeds_hi is not None
    assert (d.seeds_hi - d.seeds_lo) == pytest.approx(d.hi - d.lo, rel=0.15)


# --- references ------------------------------------------------------------------------------


def test_each_reference_has_its_own_table_and_a_baseline_is_subtracted() -> None:
    a = [1] * 14 + [0] * 6
    b = [1] * 8 + [0] * 12
    c = [1] * 2 + [0] * 18
    evals = [
        record("door-lock", "collage", 0, a),
        record("door-lock", "bc", 0, b),
        record("door-lock", "visual", 0, c),
    ]
    stats = compute_statistics(run(evals, methods=("bc", "visual", "collage")))
    assert stats.references == ("collage", "bc")
    cb = stats.difference("bc", "door-lock")  # COLLAGE − BC
    assert cb is not None and (cb.minuend, cb.subtrahend) == ("collage", "bc")
    assert cb.mean == pytest.approx(30.0)
    vb = stats.difference("visual", "door-lock", reference="bc")  # visual − BC
    assert vb is not None and (vb.minuend, vb.subtrahend) == ("visual", "bc")
    assert vb.mean == pytest.approx(-30.0)
    bc_collage = stats.difference("collage", "door-lock", reference="bc")  # COLLAGE − BC
    assert bc_collage is not None and bc_collage.mean == cb.mean
    assert (bc_collage.lo, bc_collage.hi, bc_collage.seeds_lo) == (cb.lo, cb.hi, cb.seeds_lo)
    assert {d.reference for d in stats.differences} == {"collage", "bc"}


def test_paired_differences_are_generic_over_unit_values() -> None:
    # Held-out log-likelihoods, say: 3 items per seed, named by id, in nats (scale 1).
    samples = {
        ("door-lock", "collage", 0): Sample(np.array([-1.0, -2.0, -1.5]), ("a", "b", "c")),
        ("door-lock", "bc", 0): Sample(np.array([-2.0, -2.5, -2.0]), ("a", "b", "c")),
        ("door-lock", "visual", 0): Sample(np.array([-3.0, -2.0, -1.0]), ("x", "y", "z")),
    }
    rows, notes = paired_differences(
        samples,
        tasks=("door-lock",),
        methods=("bc", "visual", "collage"),
        seeds=(0,),
        scale=1.0,
        unit="item",
        resamples=500,
    )
    got = {(d.reference, d.other, d.task): d for d in rows}
    d = got[("collage", "bc", "door-lock")]
    assert d.mean == pytest.approx(2 / 3) and d.units == 3 and notes == []
    assert "items differ" in got[("collage", "visual", "door-lock")].note
    assert got[("collage", "bc", AVERAGE)].mean == d.mean


# --- learning curves -------------------------------------------------------------------------


def _at(r: EvalRecord, step: int) -> EvalRecord:
    return dataclasses.replace(r, step=step)


def test_curve_combines_the_final_rollouts_and_the_snapshots() -> None:
    final = [_at(r, 600) for r in _two_methods([[1] * 8 + [0] * 2], [[1] * 4 + [0] * 6])]
    early = [_at(r, 200) for r in _two_methods([[1] * 2 + [0] * 3], [[1] * 4 + [0] * 1])]
    results = run(final)
    results.curve = early
    stats = compute_statistics(results)
    assert stats.curve_steps == (200, 600)
    assert stats.cell("collage", "door-lock").step == 600  # type: ignore[union-attr]
    c200 = stats.curve_cell("collage", "door-lock", 200)
    assert c200 is not None and c200.mean == pytest.approx(40.0) and c200.n == 5
    lo, hi = wilson_interval(2, 5)
    assert (c200.lo, c200.hi) == pytest.approx((100 * lo, 100 * hi))
    assert stats.curve_cell("collage", "door-lock", 600) == stats.cell("collage", "door-lock")
    d200 = stats.curve_difference("collage", "door-lock", 200)  # COLLAGE − BC at 200
    assert d200 is not None and d200.mean == pytest.approx(-40.0) and d200.step == 200
    d600 = stats.curve_difference("collage", AVERAGE, 600)
    assert d600 is not None and d600.mean == pytest.approx(40.0)
    assert stats.curve_difference("bc", "door-lock", 200) is None  # BC is the reference
    assert compute_statistics(run(final)).curve == ()  # no snapshots, no curve


def test_a_changed_record_is_recomputed_not_looked_up() -> None:
    rng = np.random.default_rng(8)
    evals = [
        record(t, m, s, rng.random(10) < 0.5)
        for t in ("door-lock", "door-unlock")
        for m in ("bc", "visual", "collage")
        for s in (0, 1)
    ]
    results = run(
        evals, tasks=("door-lock", "door-unlock"), methods=("bc", "visual", "collage"), seeds=(0, 1)
    )
    compute_statistics(results)  # warms the memo
    flipped = tuple(not x for x in evals[0].successes)
    results.evaluations[0] = dataclasses.replace(
        evals[0], successes=flipped, success_rate=sum(flipped) / 10
    )
    warm = compute_statistics(results)
    _MEMO.clear()
    assert warm == compute_statistics(results)


def test_offline_records_give_cells_and_paired_differences_to_bc() -> None:
    from collage.experiment.results import OfflineRecord
    from collage.experiment.stats import compute_statistics

    rng = np.random.default_rng(0)
    recs = []
    for task in ("a", "b"):
        for seed in (0, 1, 2):
            for fold in range(5):
                base = rng.normal(-5.0, 0.3)  # the fold's own difficulty, shared by methods
                for method, shift in (("bc", 0.0), ("visual", 1.0), ("collage", 0.0)):
                    ll = base + shift + rng.normal(0, 0.05)
                    recs.append(
                        OfflineRecord(
                            task, method, seed, fold, ll, 5 * ll, 0.1 - shift / 20, 0.2, 40
                        )
                    )
    res = RunResults(
        "r", "", {}, {}, ["a", "b"], ["bc", "visual", "collage"], [0, 1, 2], offline=recs
    )
    stats = compute_statistics(res, resamples=2000)
    cell = next(
        c
        for c in stats.offline
        if (c.method, c.task, c.metric) == ("visual", "a", "log_likelihood")
    )
    assert cell.units == 15 and cell.seeds == 3 and cell.lo < cell.mean < cell.hi
    avg = next(
        c
        for c in stats.offline
        if (c.method, c.task, c.metric) == ("visual", "Avg.", "log_likelihood")
    )
    assert avg.units == 30
    diff = {(d.other, d.task, d.metric): d for d in stats.offline_differences}
    # Paired by fold, the fold's shared difficulty cancels: visual's +1 is clear, collage's 0
    # is not told apart from BC.
    v = diff[("visual", "Avg.", "log_likelihood")]
    assert v.minuend == "visual" and v.subtrahend == "bc"
    assert v.mean == pytest.approx(1.0, abs=0.05) and v.seeds_excludes_zero
    assert 0.9 < v.seeds_lo < v.seeds_hi < 1.1
    c = diff[("collage", "Avg.", "log_likelihood")]
    assert c.seeds_lo < 0 < c.seeds_hi
    assert diff[("visual", "a", "mse")].mean == pytest.approx(-0.05)
    # It round-trips through results.json's statistics section.
    from collage.experiment.stats import Statistics

    again = Statistics.from_dict(stats.to_dict())
    assert again.offline == stats.offline and again.offline_differences == stats.offline_differences


def test_offline_validity_ranks_offline_scores_against_success() -> None:
    from collage.experiment.results import OfflineRecord
    from collage.experiment.stats import compute_statistics

    methods = ["bc", "visual", "collage", "motion"]
    quality = {"bc": 0.6, "visual": 0.3, "collage": 0.45, "motion": 0.1}
    evals, offline = [], []
    for task in ("a", "b"):
        for m in methods:
            k = round(20 * quality[m])
            evals.append(
                EvalRecord(
                    task, m, 0, k / 20, 20, tuple([True] * k + [False] * (20 - k)), tuple(range(20))
                )
            )
            offline += [
                OfflineRecord(
                    task, m, 0, f, -10 + 10 * quality[m] + f / 100, 0.0, 1 - quality[m], 0.0, 10
                )
                for f in range(3)
            ]
    res = RunResults("r", "", {}, {}, ["a", "b"], methods, [0], evaluations=evals, offline=offline)
    v = {x.metric: x for x in compute_statistics(res, resamples=500).offline_validity}
    assert v["log_likelihood"].pairs == 8
    assert v["log_likelihood"].rho == pytest.approx(1.0)
    assert v["mse"].rho == pytest.approx(-1.0)
    assert v["log_likelihood_chunk"].rho is None  # constant: undefined, not 0
    assert v["log_likelihood"].lo is not None and v["log_likelihood"].lo <= 1.0


# --- every single modality in hindsight (do the weights pick what helps?) ---------------------


def _hindsight_run() -> RunResults:
    """Two targets, two seeds, 10 rollouts: visual best on door-lock, motion on door-unlock
    and on the average; COLLAGE exactly at the per-target oracle, COLLAGE+T at 0."""
    rates = {
        ("door-lock", "visual"): 9,
        ("door-lock", "motion"): 2,
        ("door-unlock", "visual"): 1,
        ("door-unlock", "motion"): 10,
    }
    evals = []
    for seed in (0, 1):
        for (task, m), k in rates.items():
            evals.append(record(task, m, seed, [1] * k + [0] * (10 - k)))
        for task, m in (("door-lock", "visual"), ("door-unlock", "motion")):
            k = rates[(task, m)]
            evals.append(record(task, "collage", seed, [1] * k + [0] * (10 - k)))
        for task in ("door-lock", "door-unlock"):
            evals.append(record(task, "collage-fallback", seed, [0] * 10))
            evals.append(record(task, "bc", seed, [1] * 5 + [0] * 5))
    weights = [
        TaskWeights(t, s, {"visual": wv, "motion": 1 - wv})
        for s in (0, 1)
        for t, wv in (("door-lock", 0.7), ("door-unlock", 0.4))
    ]
    return run(
        evals,
        tasks=("door-lock", "door-unlock"),
        methods=("bc", "visual", "motion", "collage", "collage-fallback"),
        seeds=(0, 1),
        weights=weights,
    )


def test_hindsight_picks_each_targets_best_single_modality_and_the_best_on_average() -> None:
    stats = compute_statistics(_hindsight_run(), resamples=500)
    best = {h.task: h.best for h in stats.hindsight}
    assert best == {"door-lock": "visual", "door-unlock": "motion", AVERAGE: "motion"}
    assert all(h.singles == ("visual", "motion") for h in stats.hindsight)
    cell = {(c.method, c.task): c for c in stats.hindsight_cells}
    # the oracle: 90% on door-lock, 100% on door-unlock; motion on average (20 + 100) / 2
    assert cell[(ORACLE, "door-lock")].mean == pytest.approx(90.0)
    assert cell[(ORACLE, AVERAGE)].mean == pytest.approx(95.0)
    assert cell[(ORACLE, AVERAGE)].n == 40
    assert cell[(BEST_SINGLE, AVERAGE)].mean == pytest.approx(60.0)
    assert cell[(BEST_SINGLE, "door-lock")].mean == pytest.approx(20.0)


def test_hindsight_differences_pair_weighted_methods_with_the_oracle() -> None:
    stats = compute_statistics(_hindsight_run(), resamples=500)
    diff = {(d.reference, d.other, d.task): d for d in stats.hindsight_differences}
    # COLLAGE equals the oracle episode by episode: a zero difference, a zero interval
    at_oracle = diff[("collage", ORACLE, AVERAGE)]
    assert at_oracle.mean == pytest.approx(0.0) and at_oracle.seeds_lo == pytest.approx(0.0)
    assert not at_oracle.seeds_excludes_zero
    # ... and beats the best-on-average single modality (motion) on door-lock by 70 points
    assert diff[("collage", BEST_SINGLE, "door-lock")].mean == pytest.approx(70.0)
    assert diff[("collage", BEST_SINGLE, "door-lock")].excludes_zero
    below = diff[("collage-fallback", ORACLE, AVERAGE)]
    assert below.mean == pytest.approx(-95.0) and below.seeds_excludes_zero
    assert {d.other for d in stats.hindsight_differences} == {ORACLE, BEST_SINGLE}


def test_hindsight_weight_ranks_and_curve_steps() -> None:
    results = _hindsight_run()
    # a snapshot at step 100 where the single modalities swap on door-lock
    snap = [dataclasses.replace(r, step=100) for r in results.evaluations]
    snap = [
        dataclasses.replace(r, successes=tuple(not x for x in r.successes))
        if r.task == "door-lock" and r.method in ("visual", "motion")
        else r
        for r in snap
    ]
    snap = [dataclasses.replace(r, success_rate=sum(r.successes) / r.episodes) for r in snap]
    results = dataclasses.replace(
        results, evaluations=[dataclasses.replace(r, step=200) for r in results.evaluations]
    )
    results.curve = snap
    stats = compute_statistics(results, resamples=200)
    picks = {(h.step, h.task): h.best for h in stats.hindsight}
    assert picks[(100, "door-lock")] == "motion" and picks[(200, "door-lock")] == "visual"
    ranks = {(r.step, r.task): r for r in stats.curve_spearman}
    assert set(ranks) == {(s, t) for s in (100, 200) for t in ("door-lock", "door-unlock")}
    assert ranks[(200, "door-lock")].success == pytest.approx((90.0, 20.0))
    assert ranks[(100, "door-lock")].success == pytest.approx((10.0, 80.0))
    roundtrip = type(stats).from_dict(json.loads(json.dumps(stats.to_dict())))
    assert roundtrip == stats


def test_no_hindsight_without_single_modality_methods() -> None:
    evals = _two_methods([[1, 0, 1]], [[0, 0, 1]])
    stats = compute_statistics(run(evals))
    assert stats.hindsight == () and stats.hindsight_differences == ()
