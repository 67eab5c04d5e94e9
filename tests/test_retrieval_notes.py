"""The report says what happened (issue 20, item 2): each fallback a retrieval takes is a
note beside the set it affects, in the retrieve stage's summary, results.json and the
report."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from collage.cli import main
from collage.data import write_robomimic
from collage.experiment.report import fallback_notes
from collage.experiment.results import Composition, RunResults
from collage.features.types import FrameEmbeddings
from collage.retrieval import (
    LanguageParams,
    TargetSegment,
    retrieve_language,
    retrieve_states,
    retrieve_subtrajectories,
)
from collage.retrieval.kinds import RetrievalInputs, RetrievalOptions, retrieve
from test_data_robomimic import make_episode
from test_retrieval import OPTS, _lang, embeddings
from test_retrieval_cli import files  # noqa: F401 (a fixture)
from test_run_cli import TINY


def retrieve_subtrajectories_notes(
    target: FrameEmbeddings, segs: list[TargetSegment], prior: FrameEmbeddings, *, k: int
) -> list[str]:
    notes: list[str] = []
    retrieve_subtrajectories(target, segs, prior, modality="visual", k=k, options=OPTS, notes=notes)
    return notes


def test_language_below_its_threshold_keeps_the_closest_and_says_so() -> None:
    prior = _lang(np.array([[1, 0.1, 0], [0, 1, 0], [1, 0, 0], [0.5, 0.5, 0.7]]), "p")
    notes: list[str] = []
    far = _lang(np.array([[0.0, 0.0, 1.0]]), "t")
    m = retrieve_language(
        far, prior, [100, 100, 40, 100], 30, params=LanguageParams(threshold=0.99), notes=notes
    )
    assert [x.episode_key for x in m] == ["p_3"]
    assert notes == [
        "no prior instruction reached the similarity threshold 0.99 (best "
        "0.704); kept the single closest episode: 'p_3'"
    ]
    notes.clear()  # above the threshold, enough frames: nothing to say
    near = _lang(np.array([[1.0, 0.0, 0.0]]), "t")
    retrieve_language(
        near, prior, [100, 100, 40, 100], 90, params=LanguageParams(threshold=0.9), notes=notes
    )
    assert notes == []
    retrieve_language(
        near, prior, [100, 100, 40, 100], 500, params=LanguageParams(threshold=0.9), notes=notes
    )
    assert notes == ["the 2 selected demos hold 140 frames, fewer than the 500-frame budget"]


def test_fewer_than_k_sub_trajectories_is_a_note() -> None:
    prior = embeddings([20, 25, 30], 8, 0)
    target = embeddings([24], 8, 1, prefix="target")
    segs = [TargetSegment(0, 0, 12), TargetSegment(0, 12, 24)]
    notes = retrieve_subtrajectories_notes(target, segs, prior, k=10)
    assert notes == [
        "retrieved 6 of 10 sub-trajectories (5 per segment x 2 segments): 2 "
        "segment(s) got fewer (at most one match per prior episode; the prior "
        "has 3)"
    ]
    assert retrieve_subtrajectories_notes(target, segs, prior, k=4) == []
    assert retrieve_subtrajectories_notes(target, segs, prior, k=1) == [
        "k=1 is smaller than the 2 target segments: 1 match per segment, 2 in all"
    ]


def test_a_per_state_budget_cut_through_ties_is_a_note() -> None:
    # 10 prior states at distance 0 from the one target state, 90 farther: a 5-state
    # budget keeps 5 of the 10 tied ones by frame order.
    rows = np.zeros((100, 3), np.float32)
    rows[10:] = np.arange(1, 91, dtype=np.float32)[:, None]
    prior = FrameEmbeddings(rows, np.array([0, 50, 100]), ("a", "b"), "vae", "f")
    target = FrameEmbeddings(np.zeros((1, 3), np.float32), np.array([0, 1]), ("t",), "vae", "f")
    notes: list[str] = []
    m = retrieve_states(target, prior, fraction=0.05, progress=False, notes=notes)
    assert [x.start for x in m] == [0, 1, 2, 3, 4]
    assert notes == [
        "the budget of 5 states (state_fraction) cut through 10 states at the "
        "same distance 0: 5 kept, 5 left out, by frame order"
    ]
    notes.clear()
    retrieve_states(target, prior, fraction=0.1, progress=False, notes=notes)  # all 10 kept
    assert notes == []
    # The one dispatch passes them through.
    retrieve(
        "state",
        RetrievalInputs(target=target, prior=prior, prior_lengths=[50, 50]),
        RetrievalOptions(state_fraction=0.05),
        notes,
    )
    assert len(notes) == 1 and "cut through 10 states" in notes[0]


def test_notes_reach_results_json_and_the_report(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    write_robomimic(
        tmp_path / "prior.hdf5",
        [make_episode(i, t=12, rich=False, instruction="pick up the red block") for i in range(3)],
    )
    write_robomimic(
        tmp_path / "target.hdf5",
        [
            make_episode(10 + i, t=12, rich=False, instruction="open the top drawer")
            for i in range(2)
        ],
    )
    cfg = tmp_path / "exp.toml"
    cfg.write_text(TINY.format(methods='["language"]', run_extra="").replace("k = 2", "k = 40"))
    run_dir = tmp_path / "run"
    assert main(["run", str(cfg), "--run-dir", str(run_dir)]) == 0
    capsys.readouterr()
    doc = json.loads((run_dir / "results.json").read_text())
    notes = {c["retrieval"]: c["notes"] for c in doc["compositions"]}
    assert any(
        "no prior instruction reached the similarity threshold 0.70" in n
        and "kept the single closest episode" in n
        for n in notes["language"]
    )
    assert any(
        n.startswith("retrieved ") and "of 40 sub-trajectories" in n for n in notes["visual"]
    )  # 3 prior episodes cannot give 40
    report = (run_dir / "report" / "report.md").read_text()
    table = report.index("## Retrieved data by source task")
    line = report.index("- target / language: no prior instruction reached")
    assert table < line < report.index("## Figures")  # beside the sets, not at the end
    html = (run_dir / "report" / "report.html").read_text()
    assert "target / language: no prior instruction reached" in html
    # Old results.json files (no notes) still load.
    results = RunResults.load(run_dir)
    assert results.compositions[0].notes
    old = dict(
        doc,
        compositions=[{k: v for k, v in c.items() if k != "notes"} for c in doc["compositions"]],
    )
    (run_dir / "results.json").write_text(json.dumps(old))
    assert RunResults.load(run_dir).compositions[0].notes == ()
    assert fallback_notes(RunResults.load(run_dir)) == []
    assert Composition("t", "v", {}).notes == ()


def test_collage_retrieve_prints_the_notes(
    files: dict[str, Path],  # noqa: F811
    capsys: pytest.CaptureFixture[str],
) -> None:
    root = files["root"]
    out = root / "notes.parquet"
    assert (
        main(
            [
                "retrieve",
                "--prior",
                str(files["prior"]),
                "--target",
                str(files["target"]),
                "--cache",
                str(root / "cache"),
                "--quiet",
                "--modality",
                "visual",
                "--set",
                "image_size=32",
                "--k",
                "20",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    lines = capsys.readouterr().out.splitlines()
    assert "note: retrieved 12 of 20 sub-trajectories (10 per segment x 2 segments)" in (lines[-1])
