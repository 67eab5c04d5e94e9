"""Retrieval precision against task labels: distinct frames, recall, chance, defaults."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import pytest

from collage.errors import UserError
from collage.experiment.precision import (
    FROM_CONFIG,
    OWN_TASK,
    PriorLabels,
    SetPrecision,
    distinct_frames,
    relevant_tasks,
    set_precision,
)
from collage.experiment.results import RunResults, TaskWeights
from collage.retrieval.matches import Match, read_matches, write_matches

if TYPE_CHECKING:
    from collage.data.episode import Dataset

# A prior of four episodes: two of door-lock (100 and 50 frames), one of door-unlock (80),
# one of reach (70): 300 frames, 150 of them door-lock.
PRIOR = PriorLabels(("door-lock", "door-unlock", "door-lock", "reach"), (100, 80, 50, 70))


def _match(episode: int, start: int, end: int, rank: int = 0) -> Match:
    return Match(
        "visual", "demo_0", 0, 30, "prior", f"demo_{episode}", episode, start, end, 0.5, rank
    )


def test_precision_recall_chance_on_a_matches_table(tmp_path: Path) -> None:
    matches = [
        _match(0, 10, 40),  # door-lock, frames 10..39
        _match(0, 30, 60, 1),  # overlaps the first: 40..59 are new (50 distinct in all)
        _match(0, 20, 30, 2),  # inside the first: nothing new
        _match(1, 0, 25),  # door-unlock: 25 frames
        _match(2, 45, 60),  # door-lock, clipped to its 50 frames: 45..49
        _match(3, 60, 70),  # reach: 10 frames
    ]
    write_matches(tmp_path / "matches.parquet", matches)
    got = set_precision(
        "door-lock", "visual", read_matches(tmp_path / "matches.parquet"), PRIOR, ("door-lock",)
    )
    assert distinct_frames(matches, PRIOR.lengths) == {0: 50, 1: 25, 2: 5, 3: 10}
    assert got.frames == 90 and got.relevant_frames == 55
    assert got.precision == pytest.approx(55 / 90)
    assert got.prior_frames == 300 and got.prior_relevant_frames == 150
    assert got.recall == pytest.approx(55 / 150)
    assert got.chance == pytest.approx(0.5)
    # two relevant tasks: the door-unlock frames count too
    both = set_precision("door-lock", "visual", matches, PRIOR, ("door-lock", "door-unlock"))
    assert both.relevant_frames == 80 and both.prior_relevant_frames == 230
    assert both.chance == pytest.approx(230 / 300)


def test_undefined_shares_are_none_not_zero() -> None:
    empty = set_precision("door-lock", "visual", [], PRIOR, ("door-lock",))
    assert empty.frames == 0 and empty.precision is None and empty.recall == 0.0
    absent = set_precision("door-lock", "visual", [_match(3, 0, 5)], PRIOR, ("box-close",))
    assert absent.precision == 0.0 and absent.recall is None and absent.chance == 0.0


def test_relevance_from_the_config_else_the_targets_own_task() -> None:
    relevant = {"door-lock": ("door-unlock",)}
    assert relevant_tasks("door-lock", relevant, PRIOR) == (("door-unlock",), FROM_CONFIG)
    # no entry: its own task, when the prior holds episodes of it (a positive control)
    assert relevant_tasks("reach", relevant, PRIOR) == (("reach",), OWN_TASK)
    assert relevant_tasks("door-lock", {}, PRIOR) == (("door-lock",), OWN_TASK)
    # its own demonstrations' label (an instruction, for user files) where given
    assert relevant_tasks("KITCHEN_3", {}, PRIOR, own_task="reach") == (("reach",), OWN_TASK)
    assert relevant_tasks("box-close", {}, PRIOR) is None  # the prior lacks it: omitted


def test_precision_roundtrips_through_results_json_and_ranks_the_weights(
    tmp_path: Path,
) -> None:
    def share(mod: str, p: float) -> SetPrecision:
        return SetPrecision(
            "door-lock",
            mod,
            ("door-lock",),
            FROM_CONFIG,
            100,
            round(100 * p),
            300,
            150,
            p,
            p / 3,
            0.5,
        )

    results = RunResults(
        name="p",
        config_text="",
        config={},
        versions={},
        tasks=["door-lock"],
        methods=["bc"],
        seeds=[0],
        weights=[
            TaskWeights(
                "door-lock", 0, {"visual": 0.4, "motion": 0.1, "shape": 0.3, "language": 0.2}
            )
        ],
        precision=[
            share("visual", 0.9),
            share("motion", 0.2),
            share("shape", 0.5),
            share("language", 0.6),
        ],
    )
    results.save(tmp_path)
    loaded = RunResults.load(tmp_path)
    assert loaded.precision == results.precision
    assert loaded.statistics is not None
    (rank,) = loaded.statistics.precision_ranks
    assert rank.modalities == ("visual", "motion", "shape", "language")
    assert rank.rho == pytest.approx(0.8)  # ranks (4, 1, 3, 2) against (4, 1, 2, 3)
    results.precision = results.precision[:2]
    results.save(tmp_path)
    again = RunResults.load(tmp_path).statistics
    assert again is not None
    (rank,) = again.precision_ranks
    assert rank.rho is None and "with precision (needs 3)" in rank.note


def _config(extra: str) -> str:
    return (
        "[data]\nsource = 'metaworld'\nprior_tasks = ['door-open', 'reach']\n"
        f"target_tasks = ['door-lock', 'box-close']\n{extra}\n"
    )


def test_relevant_is_validated() -> None:
    from collage.experiment.config import parse_config

    cfg = parse_config(_config("relevant = { 'door-lock' = ['door-open', 'reach'] }"))
    assert cfg.data.metaworld is not None
    assert cfg.data.metaworld.relevant == {"door-lock": ("door-open", "reach")}
    for bad, message in (
        ("relevant = { 'door-x' = ['reach'] }", "'door-x' is not a target task"),
        ("relevant = { 'door-lock' = [] }", "relevant.door-lock"),
        ("relevant = { 'door-lock' = 'reach' }", "expected a list"),
        ("relevant = { 'door-lock' = ['reach', 'reach'] }", "listed twice"),
    ):
        with pytest.raises(UserError, match=message):
            parse_config(_config(bad))


def test_relevant_of_user_files_names_their_targets(tmp_path: Path) -> None:
    from collage.experiment.config import parse_config

    text = (
        "[data]\nsource = 'files'\nprior = ['prior.hdf5']\n"
        "targets = ['KITCHEN_3_demo.hdf5']\n[eval]\nenv = 'none'\n"
    )
    ok = parse_config(
        text.replace("[eval]", "relevant = { 'KITCHEN_3' = ['turn on the stove'] }\n[eval]"),
        check_paths=False,
    )
    assert ok.data.files is not None and ok.data.files.relevant["KITCHEN_3"] == (
        "turn on the stove",
    )
    with pytest.raises(UserError, match=r"\[data\].relevant: 'KITCHEN_4' is not a target"):
        parse_config(
            text.replace("[eval]", "relevant = { 'KITCHEN_4' = ['x'] }\n[eval]"), check_paths=False
        )


class _Episode:
    def __init__(self, task: str, n: int) -> None:
        self.task, self.n = task, n

    def __len__(self) -> int:
        return self.n


def test_runner_collects_each_sets_precision_without_moving_a_key(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Runner.collect reads each retrieve stage's matches and the prior's labels (opened
    once); the relevant map moves no stage key."""
    from collage.experiment import stages
    from collage.experiment.config import parse_config
    from collage.experiment.runner import Runner
    from collage.experiment.stages.common import write_json
    from collage.experiment.store import StageOutput

    text = (
        "[run]\nmethods = ['bc', 'visual', 'collage']\n[data]\nsource = 'metaworld'\n"
        "prior_tasks = ['door-open', 'door-close']\ntarget_tasks = ['door-lock', "
        "'door-unlock']\n[policy.train]\nsteps = 10\n[eval]\nepisodes = 2\n"
    )
    cfg = parse_config(text + "")
    mapped = parse_config(
        text.replace("[policy.train]", "relevant = { 'door-lock' = ['door-open'] }\n[policy.train]")
    )
    plain_keys = [n.key for n in Runner(cfg, tmp_path / "a").plan().graph]
    runner = Runner(mapped, tmp_path / "b")
    plan = runner.plan()
    assert [n.key for n in plan.graph] == plain_keys
    opened: list[Path] = []

    def fake_open(folder: Path) -> Dataset:
        from collage.data.episode import Dataset

        opened.append(folder)
        return Dataset(
            [_Episode("door-open", 100), _Episode("door-close", 100)],  # type: ignore[list-item]
            path="prior",
        )

    monkeypatch.setattr(stages, "open_data", fake_open)
    outputs: dict[str, StageOutput] = {}
    prior = plan.retrieve[("door-lock", "visual")].input("prior")
    outputs[prior.key] = StageOutput("generate", prior.key, tmp_path / "prior", 1.0, 1.0, False)
    for (task, name), node in plan.retrieve.items():
        folder = tmp_path / "sets" / f"{task}-{name}"
        folder.mkdir(parents=True)
        # 60 distinct frames of door-open (overlapping spans), 20 of door-close
        write_matches(
            folder / stages.MATCHES, [_match(0, 0, 50), _match(0, 10, 60, 1), _match(1, 0, 20, 2)]
        )
        write_json(
            folder / stages.SUMMARY,
            {"matches": 3, "frames": 120, "by_task": {"door-open": 2, "door-close": 1}},
        )
        outputs[node.key] = StageOutput("retrieve", node.key, folder, 1.0, 1.0, False)
    res = runner.collect(plan, outputs)
    # door-lock: door-open is relevant; door-unlock: no entry, and the prior lacks its
    # own task, so it has no precision
    assert {p.task for p in res.precision} == {"door-lock"}
    assert {p.retrieval for p in res.precision} == {
        n for (t, n) in plan.retrieve if t == "door-lock"
    }
    p = res.precision[0]
    assert (p.frames, p.relevant_frames, p.precision) == (80, 60, 0.75)
    assert p.recall == pytest.approx(0.6) and p.chance == pytest.approx(0.5)
    runner.collect(plan, outputs)
    assert len(opened) == 1  # the prior's labels are read once
