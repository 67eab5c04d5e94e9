"""The rendered report against checked-in files (tests/golden/report.md, report.html): an
edit that changes what the report says, or how either renderer draws a table, shows here
as a diff. After an intended change, rewrite them and read the diff before committing:

    PYTHONPATH=src python tests/test_report_golden.py --write
"""

from __future__ import annotations

import dataclasses
import re
import sys
import tempfile
from pathlib import Path

from collage.experiment.precision import FROM_CONFIG, OWN_TASK, SetPrecision
from collage.experiment.report import write_report
from collage.experiment.results import Composition, PolicyRef, RunResults, TaskWeights
from test_report import _with_curve

GOLDEN = Path(__file__).resolve().parent / "golden"
PNG = re.compile(r"data:image/png;base64,[A-Za-z0-9+/=]+")


def _run(run_dir: Path) -> RunResults:
    """Every section: Table 1, deploy, differences, curves, weights (with scores, a one-hot
    warning, COLLAGE+T), retrieved data (fallback notes, another embodiment), precision,
    policies, notes; text that HTML must escape."""
    res = _with_curve(run_dir)
    res.name = "golden <&'>"
    res.versions = {"python": "3.11", "numpy": "2.0"}  # not this machine's: stable text
    res.weights = [
        TaskWeights(
            "door-lock-v3",
            1,
            {"visual": 0.995, "motion": 0.005},
            {"visual": -3.0, "motion": -40.0},
            temperature=2.0,
            reduction="mean",
            action_dim=4,
        ),
        TaskWeights("door-unlock-v3", 1, {"visual": 0.6, "motion": 0.4}),
        TaskWeights("door-lock-v3", 1, {"visual": 0.3, "target": 0.7}, method="collage-fallback"),
    ]
    res.compositions = [
        Composition(
            "door-lock-v3",
            "visual",
            {"door-open-v3": 70, "reach-v3": 30},
            frames=300,
            notes=("fewer than K matches <below the threshold> & 'cut'",),
            by_dataset={"mw": 60, "aloha": 40},
            embodiments={"mw": "sawyer", "aloha": "aloha"},
            target_embodiment="sawyer",
        )
    ]
    res.precision = [
        SetPrecision(
            "door-lock-v3",
            "visual",
            ("door-open-v3",),
            FROM_CONFIG,
            200,
            150,
            3000,
            300,
            0.75,
            0.5,
            0.1,
        ),
        SetPrecision(
            "door-unlock-v3",
            "visual",
            ("door-unlock-v3",),
            OWN_TASK,
            50,
            50,
            3000,
            100,
            1.0,
            0.5,
            100 / 3000,
        ),
    ]
    res.policies = [PolicyRef("door-lock-v3", "collage", 1, "policies/door-lock-v3/collage-seed1")]
    res.notes = ['a run note with <markup> & "quotes"']
    return dataclasses.replace(res)


def _render(run_dir: Path) -> tuple[str, str]:
    _run(run_dir).save(run_dir)
    md, page = write_report(run_dir)
    # the figures' bytes depend on matplotlib's version: compared by name, not content
    return md.read_text(), PNG.sub("data:image/png;base64,…", page.read_text())


def test_report_matches_the_golden_files(tmp_path: Path) -> None:
    md, page = _render(tmp_path)
    assert md == (GOLDEN / "report.md").read_text(), "report.md moved: see this file's doc"
    assert page == (GOLDEN / "report.html").read_text(), "report.html moved: see this file's doc"


if __name__ == "__main__" and sys.argv[1:] == ["--write"]:
    with tempfile.TemporaryDirectory() as tmp:
        md, page = _render(Path(tmp))
    (GOLDEN / "report.md").write_text(md)
    (GOLDEN / "report.html").write_text(page)
    print(f"wrote {GOLDEN / 'report.md'} and {GOLDEN / 'report.html'}")
