"""The run decides: which method to deploy (ranked, the ones not separated from the best
named), why the weights are what they are, and where the retrieved data came from."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from collage.commands.experiment import summary_text
from collage.experiment.collect import matches_by_dataset
from collage.experiment.report import (
    dataset_rows,
    decision_lines,
    embodiment_warnings,
    ranking_rows,
    read_weights,
    weights_explained_rows,
    write_report,
)
from collage.experiment.results import (
    Composition,
    EvalRecord,
    OfflineRecord,
    PolicyRef,
    RunResults,
    TaskWeights,
)
from collage.experiment.stages.common import concat_datasets, dataset_parts
from collage.experiment.stats import AVERAGE, compute_statistics, wilson_interval
from collage.weighting import softmax_weights, temperature_for

RESAMPLES = 2000  # enough for intervals this far from 0, fast


def _record(task: str, method: str, seed: int, successes: list[bool]) -> EvalRecord:
    return EvalRecord(
        task,
        method,
        seed,
        sum(successes) / len(successes),
        len(successes),
        tuple(successes),
        tuple(700 + e for e in range(len(successes))),
    )


def _policies(tasks: list[str], methods: list[str], seeds: list[int]) -> list[PolicyRef]:
    return [
        PolicyRef(t, m, s, f"policies/{t}/{m}-seed{s}")
        for t in tasks
        for m in methods
        for s in seeds
    ]


def _rollouts() -> RunResults:
    """One seed, 20 episodes: COLLAGE succeeds on 12, NA-Fusion on 8 of the same ones
    (paired: separated, though their Wilson intervals overlap), BC on 11 others (within)."""
    n = 20
    collage = [e < 12 for e in range(n)]
    na = [e < 8 for e in range(n)]
    bc = [e >= 9 for e in range(n)]  # 11 successes, paired differences of both signs
    tasks, methods = ["door-lock"], ["bc", "na-fusion", "collage"]
    res = RunResults("decide", "", {}, {}, tasks, methods, [0])
    res.evaluations = [
        _record("door-lock", "bc", 0, bc),
        _record("door-lock", "na-fusion", 0, na),
        _record("door-lock", "collage", 0, collage),
    ]
    res.policies = _policies(tasks, methods, [0])
    return res


def test_ranking_by_rollouts_uses_the_paired_differences() -> None:
    stats = compute_statistics(_rollouts(), resamples=RESAMPLES)
    r = stats.ranking("door-lock")
    assert r is not None and r.score == "success" and r.interval == "episodes"
    assert r.methods == ("collage", "bc", "na-fusion") and r.best == "collage"
    assert r.means == pytest.approx((60.0, 55.0, 40.0))
    # the unpaired intervals of COLLAGE and NA-Fusion overlap ...
    assert wilson_interval(8, 20)[1] > wilson_interval(12, 20)[0]
    # ... but every NA-Fusion success is a COLLAGE success: paired, it is separated
    d = stats.ranking_difference("na-fusion", "door-lock")
    assert d is not None and d.mean == pytest.approx(20.0) and d.excludes_zero
    assert r.within == ("bc",)
    assert stats.ranking(AVERAGE) is not None


def test_ranking_with_seeds_decides_on_the_seeds_interval(tmp_path: Path) -> None:
    """Two seeds that disagree: the episodes interval separates, seeds+episodes does not."""
    n = 30
    res = RunResults("decide", "", {}, {}, ["door-lock"], ["bc", "collage"], [0, 1])
    res.evaluations = [
        _record("door-lock", "collage", 0, [True] * n),
        _record("door-lock", "bc", 0, [False] * n),
        _record("door-lock", "collage", 1, [e < 10 for e in range(n)]),
        _record("door-lock", "bc", 1, [e < 12 for e in range(n)]),
    ]
    res.save(tmp_path)
    stats = RunResults.load(tmp_path).statistics
    assert stats is not None  # the rankings round-trip through results.json
    r = stats.ranking("door-lock")
    assert r is not None and r.interval == "seeds+episodes" and r.best == "collage"
    d = stats.ranking_difference("bc", "door-lock")
    assert d is not None and d.excludes_zero and not d.seeds_excludes_zero
    assert r.within == ("bc",)


def test_summary_names_the_policy_to_deploy_and_the_methods_within_its_interval() -> None:
    text = summary_text(_rollouts(), "decide", 1)
    assert "Ranked by rollout success (%), best first" in text
    assert (
        "door-lock: deploy COLLAGE (policies/door-lock/collage-seed0); BC is within its interval"
    ) in text
    assert "below (separated)" in text  # NA-Fusion's row


def _offline_only() -> RunResults:
    """No rollouts: offline scores of BC, the four single modalities and COLLAGE, two
    seeds × three folds; COLLAGE's weights ordered as the single modalities' scores."""
    tasks = ["door-lock"]
    quality = {
        "bc": -6.0,
        "visual": -2.0,
        "motion": -3.0,
        "shape": -4.0,
        "language": -5.0,
        "collage": -1.0,
    }
    res = RunResults("offline", "", {}, {}, tasks, list(quality), [0, 1])
    res.offline = [
        OfflineRecord("door-lock", m, s, f, q + f / 10 + s / 20, 0.0, 0.1, 0.1, 5)
        for m, q in quality.items()
        for s in (0, 1)
        for f in range(3)
    ]
    scores = {"visual": -2.0, "motion": -3.0, "shape": -4.0, "language": -5.0}
    w = softmax_weights(list(scores.values()), 2.0)
    res.weights = [
        TaskWeights(
            "door-lock",
            0,
            dict(zip(scores, map(float, w), strict=True)),
            scores,
            "collage",
            2.0,
            "mean",
            4,
        )
    ]
    res.policies = _policies(tasks, list(quality), [0, 1])
    return res


def test_an_offline_only_run_ranks_by_held_out_log_likelihood() -> None:
    res = _offline_only()
    stats = compute_statistics(res, resamples=RESAMPLES)
    r = stats.ranking("door-lock")
    assert r is not None and r.score == "log_likelihood" and r.interval == "seeds+folds"
    assert r.methods[:2] == ("collage", "visual") and r.within == ()
    rho = stats.spearman[0]
    assert rho.score == "log_likelihood" and rho.rho == pytest.approx(1.0)
    assert rho.modalities == ("visual", "motion", "shape", "language")
    text = summary_text(res, "offline", 2)
    assert "(no evaluations)" not in text
    assert "No rollouts in this run: offline evaluation only." in text
    assert "Held-out log-likelihood of the first action" in text
    assert "Ranked by held-out log-likelihood" in text
    # seed 1 scores higher on every fold: its policy is the one to deploy
    assert "door-lock: deploy COLLAGE (policies/door-lock/collage-seed1)" in text
    assert "door-lock / COLLAGE: visual 0.46 (S -2)" in text
    assert "summed over 4 action dims, mean over target pairs" in text


def test_the_report_of_an_offline_only_run_decides_and_ranks_against_offline(
    tmp_path: Path,
) -> None:
    res = _offline_only()
    res.save(tmp_path)
    md = write_report(tmp_path)[0].read_text()
    assert "## Which method to deploy" in md
    assert "- door-lock: deploy COLLAGE (policies/door-lock/collage-seed1)" in md
    assert "+1.00 (against held-out log-likelihood)" in md
    assert "undefined: 0 modalities" not in md


def _weights(scores: dict[str, float], t: float) -> TaskWeights:
    w = softmax_weights(list(scores.values()), t)
    return TaskWeights(
        "door-lock",
        0,
        dict(zip(scores, map(float, w), strict=True)),
        scores,
        "collage",
        t,
        "sum",
        7,
    )


def test_one_hot_weights_are_warned_with_a_temperature_that_spreads_them() -> None:
    w = _weights({"visual": -100.0, "motion": -150.0, "shape": -160.0}, 2.0)
    r = read_weights(w)
    assert r.spread == pytest.approx(30.0)
    assert "one-hot (w_visual = 1.000)" in r.warning
    t = temperature_for(list(w.scores.values()))
    assert t is not None and f"T ≈ {t:.3g}" in r.warning
    assert softmax_weights(list(w.scores.values()), t).max() == pytest.approx(0.6, abs=1e-6)
    header, rows = weights_explained_rows(
        RunResults("w", "", {}, {}, ["door-lock"], ["collage"], [0], weights=[w])
    )
    assert header[2] == "w (visual: S)" and rows[0][2] == "1.00 (-100)"
    assert "summed over 7 action dims" in rows[0][-2]


def test_uniform_weights_are_warned_and_a_lower_temperature_suggested() -> None:
    w = _weights({"visual": -3.00, "motion": -3.01, "shape": -3.02, "language": -3.03}, 2.0)
    r = read_weights(w)
    assert "uniform" in r.warning
    t = temperature_for(list(w.scores.values()))
    assert t is not None and t < 0.1
    assert softmax_weights(list(w.scores.values()), t).max() == pytest.approx(0.6, abs=1e-6)


def test_soft_weights_and_tied_scores() -> None:
    assert (
        read_weights(_weights({"visual": -3.0, "motion": -4.0, "shape": -5.0}, 2.0)).warning == ""
    )
    tied = read_weights(_weights({"visual": -3.0, "motion": -3.0}, 2.0))
    assert "uniform" in tied.warning and "no temperature" in tied.warning
    assert temperature_for([1.0, 1.0, 0.0]) is None  # two best: never above 0.5


def test_summary_prints_the_weights_and_their_warning() -> None:
    res = _rollouts()
    res.weights = [_weights({"visual": -100.0, "motion": -150.0}, 2.0)]
    text = summary_text(res, "decide", 1)
    assert (
        "door-lock / COLLAGE: visual 1.00 (S -100), motion 0.00 (S -150); T = 2, "
        "spread/T = 25" in text
    )
    assert "    warning: weights one-hot" in text


def test_matches_are_counted_per_prior_dataset() -> None:
    parts = [
        {"prefix": "0:", "path": "/data/bridge", "embodiment": "widowx"},
        {"prefix": "1:", "path": "/data/droid", "embodiment": "franka"},
    ]
    counts, robots = matches_by_dataset(["0:ep1", "1:ep2", "0:ep3", "0:ep1"], parts)
    assert counts == {"bridge": 3, "droid": 1}
    assert robots == {"bridge": "widowx", "droid": "franka"}
    versioned = [
        {"prefix": "0:", "path": "/data/droid/1.0.0", "embodiment": "droid"},
        {"prefix": "1:", "path": "/a/data", "name": "", "embodiment": ""},
        {"prefix": "2:", "path": "/b/data", "name": "", "embodiment": ""},
        {"prefix": "3:", "path": "/x/y", "name": "bridge_dataset", "embodiment": ""},
    ]
    assert matches_by_dataset(["0:e", "1:e", "2:e", "3:e"], versioned)[0] == {
        "droid/1.0.0": 1,
        "data #1": 1,
        "data #2": 1,
        "bridge_dataset": 1,
    }
    one = [{"prefix": "", "path": "prior", "embodiment": ""}]
    assert matches_by_dataset(["1:x", "demo_0"], one)[0] == {"prior": 2}  # no prefix to read


def test_a_concatenated_prior_knows_its_parts() -> None:
    from collage.data.episode import Dataset

    a = Dataset([], path="/d/bridge", meta={"embodiment": "widowx"})
    b = Dataset([], path="/d/droid", meta={"embodiment": "franka"})
    parts = dataset_parts(concat_datasets([a, b], "prior"))
    assert [(p["prefix"], p["embodiment"]) for p in parts] == [("0:", "widowx"), ("1:", "franka")]
    assert dataset_parts(a) == [
        {"prefix": "", "path": "/d/bridge", "name": "", "embodiment": "widowx"}
    ]


def test_sources_by_dataset_are_never_folded_and_another_embodiment_is_warned(
    tmp_path: Path,
) -> None:
    res = _rollouts()
    res.compositions = [
        Composition(
            "door-lock",
            "visual",
            {"pick": 95, "place": 5},
            400,
            (),
            {"bridge": 95, "droid": 5},
            {"bridge": "widowx", "droid": "franka"},
            "widowx",
        ),
        Composition(
            "door-lock",
            "motion",
            {"pick": 10},
            40,
            (),
            {"bridge": 10},
            {"bridge": "widowx"},
            "widowx",
        ),
    ]
    rows = dataset_rows(res)
    assert rows[0][3] == "bridge (widowx) 95%, droid (franka) 5%"  # 5%: not "others"
    assert rows[0][4] == "widowx 95%, franka 5%"
    assert embodiment_warnings(res) == [
        "door-lock / visual: 5% of its matches come from droid (franka), another embodiment "
        "than the target's (widowx)"
    ]
    assert "  warning: door-lock / visual: 5% of its matches" in summary_text(res, "d", 1)
    res.save(tmp_path)
    md = write_report(tmp_path)[0].read_text()
    assert "## Retrieved data by dataset and embodiment" in md
    assert "- Warning: door-lock / visual: 5%" in md


def test_an_unknown_embodiment_is_not_warned() -> None:
    res = _rollouts()
    res.compositions = [
        Composition(
            "door-lock", "visual", {"pick": 1}, 4, (), {"prior": 1}, {"prior": ""}, "widowx"
        )
    ]
    assert embodiment_warnings(res) == []
    assert dataset_rows(res)[0][3] == "prior (embodiment unknown) 100%"


def test_old_results_json_without_the_new_fields_loads(tmp_path: Path) -> None:
    import json

    res = _rollouts()
    res.weights = [TaskWeights("door-lock", 0, {"visual": 0.5, "motion": 0.5})]
    res.compositions = [Composition("door-lock", "visual", {"pick": 3})]
    res.save(tmp_path)
    raw = json.loads((tmp_path / "results.json").read_text())
    for w in raw["weights"]:
        for k in ("temperature", "reduction", "action_dim"):
            del w[k]
    for c in raw["compositions"]:
        for k in ("by_dataset", "embodiments", "target_embodiment"):
            del c[k]
    (tmp_path / "results.json").write_text(json.dumps(raw))
    got = RunResults.load(tmp_path)
    assert got.weights[0].action_dim == 0 and got.compositions[0].by_dataset == {}
    assert np.isclose(got.weights[0].weights["visual"], 0.5)
    write_report(tmp_path)  # renders without scores or datasets


def test_robomimic_robots_are_the_embodiment() -> None:
    from collage.data.hdf5_reader import robots_of

    assert robots_of({"env_name": "Lift", "env_kwargs": {"robots": ["Panda"]}}) == "Panda"
    assert robots_of({"env_kwargs": {"robots": "UR5e"}}) == "UR5e"
    assert robots_of({"env_name": "Lift", "env_kwargs": {}}) == "" and robots_of(None) == ""


def test_each_task_has_its_own_best_and_the_average_its_line() -> None:
    n = 20
    res = RunResults("two", "", {}, {}, ["a", "b"], ["bc", "collage"], [0])
    # each method's successes a subset of the other's: separated on each task, by 30 and
    # 20 points, but not on the average (55 against 50)
    res.evaluations = [
        _record("a", "collage", 0, [e < 14 for e in range(n)]),
        _record("a", "bc", 0, [e < 8 for e in range(n)]),
        _record("b", "collage", 0, [e < 8 for e in range(n)]),
        _record("b", "bc", 0, [e < 12 for e in range(n)]),
    ]
    res.policies = _policies(["a", "b"], ["bc", "collage"], [0])
    lines = decision_lines(res, compute_statistics(res, resamples=RESAMPLES))
    assert lines == [
        "a: deploy COLLAGE (policies/a/collage-seed0); every other method is below it (separated)",
        "b: deploy BC (policies/b/bc-seed0); every other method is below it (separated)",
        "Avg. over the targets: COLLAGE best; BC is within its interval",
    ]


def test_records_without_episodes_cannot_be_paired_so_are_not_separated() -> None:
    res = RunResults("old", "", {}, {}, ["a"], ["bc", "collage"], [0])
    res.evaluations = [EvalRecord("a", "collage", 0, 1.0, 50), EvalRecord("a", "bc", 0, 0.0, 50)]
    stats = compute_statistics(res, resamples=RESAMPLES)
    r = stats.ranking("a")
    assert r is not None and r.within == ("bc",) and r.unpaired == ("bc",)
    assert "within (not paired: no per-episode records" in ranking_rows(stats)[1][-1]
