"""The report: Table 1 numbers, bold best, weights, pies, frame strips, self-contained HTML."""

from __future__ import annotations

import base64
import json
import re
from pathlib import Path

import numpy as np
import pytest

from collage.errors import UserError
from collage.experiment.report import (
    format_table_text,
    group_small,
    success_table,
    write_report,
)
from collage.experiment.results import (
    Composition,
    EvalRecord,
    Preview,
    PreviewMatch,
    RunResults,
    StageTime,
    TaskWeights,
)


def _record(task: str, method: str, seed: int, k: int, episodes: int) -> EvalRecord:
    """k successes, on the first k episodes; episode e starts from simulator seed 500 + e."""
    successes = tuple(e < k for e in range(episodes))
    starts = tuple(500 + e for e in range(episodes))
    return EvalRecord(task, method, seed, k / episodes, episodes, successes, starts)


def _results(tmp_path: Path) -> RunResults:
    rates = {
        # (method, task): per-seed success
        ("bc", "door-lock-v3"): [0.2, 0.4],
        ("visual", "door-lock-v3"): [0.5, 0.7],
        ("collage", "door-lock-v3"): [0.9, 0.7],
        ("bc", "door-unlock-v3"): [0.1, 0.1],
        ("visual", "door-unlock-v3"): [0.6, 0.6],
        ("collage", "door-unlock-v3"): [0.4, 0.6],
    }
    evals = [
        _record(t, m, s, round(10 * r), 10)
        for (m, t), rs in rates.items()
        for s, r in zip((1, 2), rs, strict=True)
    ]
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 255, (4, 16, 16, 3), dtype=np.uint8)
    preview = Preview(
        task="door-lock-v3",
        episode_key="demo_0",
        start=3,
        end=40,
        target=frames,
        matches=(
            PreviewMatch("visual", 0, "door-open-v3", "demo_4", 10, 50, 1.5),
            PreviewMatch("motion", 0, "door-close-v3", "demo_1", 0, 30, 2.5),
        ),
        frames=(frames[::-1].copy(), frames.copy()),
    )
    (tmp_path / "previews").mkdir()
    preview.save(tmp_path / "previews" / "door-lock-v3.npz")
    return RunResults(
        name="unit",
        config_text='[run]\nname = "unit"\n',
        config={"run": {"name": "unit"}},
        versions={"python": "3.11", "numpy": np.__version__},
        tasks=["door-lock-v3", "door-unlock-v3"],
        methods=["bc", "visual", "collage"],
        seeds=[1, 2],
        started="2026-01-01T00:00:00Z",
        finished="2026-01-01T00:10:00Z",
        evaluations=evals,
        weights=[
            TaskWeights(
                "door-lock-v3", 1, {"visual": 0.5, "motion": 0.3, "shape": 0.1, "language": 0.1}
            ),
            TaskWeights(
                "door-unlock-v3", 1, {"visual": 0.2, "motion": 0.2, "shape": 0.4, "language": 0.2}
            ),
        ],
        compositions=[
            Composition(
                "door-lock-v3",
                "visual",
                {"door-open-v3": 70, "door-close-v3": 25, "reach-v3": 5},
                frames=3000,
            ),
            Composition("door-lock-v3", "motion", {"door-close-v3": 10}, frames=400),
        ],
        previews={"door-lock-v3": "previews/door-lock-v3.npz"},
        stage_times=[
            StageTime("generate", 12.0, cached=False, task="prior"),
            StageTime("train", 30.0, cached=False, task="door-lock-v3", method="bc", seed=1),
            StageTime("train", 31.0, cached=True, task="door-lock-v3", method="bc", seed=2),
        ],
    )


def test_success_table_means_stds_and_best(tmp_path: Path) -> None:
    table = success_table(_results(tmp_path))
    assert table.columns == ("door-lock-v3", "door-unlock-v3", "Avg.")
    assert table.rows == ("bc", "visual", "collage")
    collage = table.cells[2]
    assert collage[0] is not None and collage[0].mean == pytest.approx(80.0)
    assert collage[0].std == pytest.approx(10.0)  # population std over the two seeds
    # Avg. of seed 1: (0.9 + 0.4) / 2, seed 2: (0.7 + 0.6) / 2 -> 65 ± 0
    assert collage[2] is not None and collage[2].mean == pytest.approx(65.0)
    assert table.best[0] == {2}  # collage best on door-lock
    assert table.best[1] == {1}  # visual best on door-unlock
    assert table.best[2] == {2}  # visual avg 60, collage 65


def test_report_markdown_and_self_contained_html(tmp_path: Path) -> None:
    results = _results(tmp_path)
    results.save(tmp_path)
    md_path, html_path = write_report(tmp_path)
    md = md_path.read_text()
    table = md[md.index("## Success rate") : md.index("## COLLAGE − each method")]
    rows = {ln.split("|")[1].strip(): ln for ln in table.splitlines() if ln.startswith("| ")}
    # 16 of 20 pooled rollouts: Wilson [58.4, 91.9] (hand-checked in test_stats)
    assert "**80.0 ± 10.0 [58.4, 91.9]**" in rows["COLLAGE"]
    assert "30.0 ± 10.0 [" in rows["BC"] and "**" not in rows["BC"]
    assert "**60.0 ± 0.0 [" in rows["Visual"]  # best on door-unlock
    assert "n = 2 seeds (1, 2) × 10 rollouts per cell" in md
    assert "| door-lock-v3 | 0.50 | 0.30 | 0.10 | 0.10 | " in md
    assert "door-open-v3 70%" in md
    figures = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md)
    assert len(figures) == 3  # weights, one composition (door-unlock has none), one strip
    for name in figures:
        assert (md_path.parent / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    page = html_path.read_text()
    embedded = re.findall(r"src='data:image/png;base64,([A-Za-z0-9+/=]+)'", page)
    assert len(embedded) == 3
    assert all(base64.b64decode(b)[:4] == b"\x89PNG" for b in embedded)
    assert "<b>80.0 ± 10.0 [58.4, 91.9]</b>" in page
    assert "n = 2 seeds (1, 2) × 10 rollouts per cell" in page
    assert "src='report" not in page and 'src="http' not in page  # nothing external
    assert "generate" in page and "numpy" in page and "[run]" in page


def test_text_table_marks_best(tmp_path: Path) -> None:
    text = format_table_text(_results(tmp_path))
    line = next(x for x in text.splitlines() if x.startswith("COLLAGE"))
    assert "80.0 ± 10.0 [58.4, 91.9] *" in line
    assert "n = 2 seeds (1, 2) × 10 rollouts per cell" in text
    assert "Wilson" in text


def test_group_small_folds_under_ten_percent() -> None:
    assert group_small({"a": 70, "b": 25, "c": 3, "d": 2}) == {"a": 70, "b": 25, "others": 5}
    assert group_small({}) == {}


def test_report_of_a_folder_without_results_is_a_user_error(tmp_path: Path) -> None:
    with pytest.raises(UserError, match="not a run folder"):
        write_report(tmp_path)


def test_preview_roundtrip(tmp_path: Path) -> None:
    results = _results(tmp_path)
    p = Preview.load(tmp_path / results.previews["door-lock-v3"])
    assert p.target.shape == (4, 16, 16, 3) and p.target.dtype == np.uint8
    assert [m.source_task for m in p.matches] == ["door-open-v3", "door-close-v3"]
    np.testing.assert_array_equal(p.frames[1], p.target)


# --- statistics in the report ------------------------------------------------------------------


def _md_section(md: str, title: str) -> dict[str, list[str]]:
    """The table under `## title`: row label -> cells."""
    part = md[md.index(f"## {title}") :]
    part = part[: part.find("\n## ", 3)] if "\n## " in part[3:] else part
    rows = [ln for ln in part.splitlines() if ln.startswith("| ")][1:]  # past the header
    return {r.split("|")[1].strip(): [c.strip() for c in r.split("|")[2:-1]] for r in rows}


def test_numbers_in_report_md_equal_results_json(tmp_path: Path) -> None:
    from collage.experiment.report import fmt_cell, fmt_difference
    from collage.experiment.stats import AVERAGE

    _results(tmp_path).save(tmp_path)
    raw = json.loads((tmp_path / "results.json").read_text())["statistics"]
    md = write_report(tmp_path)[0].read_text()
    success = _md_section(md, "Success rate (%)")
    diffs = _md_section(md, "COLLAGE − each method")
    columns = ["door-lock-v3", "door-unlock-v3", AVERAGE]
    labels = {"bc": "BC", "visual": "Visual", "collage": "COLLAGE"}
    assert len(raw["cells"]) == 9 and len(raw["differences"]) == 12  # COLLAGE's, BC's
    for c in raw["cells"]:
        shown = success[labels[c["method"]]][columns.index(c["task"])].strip("*")
        lo, hi = c["lo"], c["hi"]
        assert shown == f"{c['mean']:.1f} ± {c['std']:.1f} [{lo:.1f}, {hi:.1f}]"
        assert shown == fmt_cell(RunResults.load(tmp_path).statistics.cell(c["method"], c["task"]))  # type: ignore[union-attr]
    tables = {"collage": diffs, "bc": _md_section(md, "Each method − BC")}
    for d in raw["differences"]:
        table = tables[d["reference"]]
        shown = table[labels[d["other"]] + " · episodes"][columns.index(d["task"])]
        text = f"{d['mean']:+.1f} [{d['lo']:+.1f}, {d['hi']:+.1f}]"
        assert shown == (f"**{text}**" if d["excludes_zero"] else text)
        assert (d["lo"] > 0 or d["hi"] < 0) == d["excludes_zero"]
        shown = table[labels[d["other"]] + " · seeds+episodes"][columns.index(d["task"])]
        text = f"[{d['seeds_lo']:+.1f}, {d['seeds_hi']:+.1f}]"
        assert shown == (f"**{text}**" if d["seeds_excludes_zero"] else text)
    for c in raw["cells"]:
        shown = success[labels[c["method"]] + " · seeds+episodes"][columns.index(c["task"])]
        assert shown == f"[{c['seeds_lo']:.1f}, {c['seeds_hi']:.1f}]"
    assert fmt_difference(None) == "–"
    # BC fails where COLLAGE succeeds on door-lock: 9 − 2 and 7 − 4 of 10 → +50 points
    bc = next(d for d in raw["differences"] if d["other"] == "bc" and d["task"] == columns[0])
    assert bc["mean"] == pytest.approx(50.0) and bc["units"] == 20 and bc["excludes_zero"]
    # ... and in BC's table it is COLLAGE − BC too (a baseline is subtracted)
    assert tables["bc"]["COLLAGE · episodes"][0] == tables["collage"]["BC · episodes"][0]
    assert tables["bc"]["Visual · episodes"][2].lstrip("*").startswith("+")  # visual beats BC


def _one_seed(tmp_path: Path) -> RunResults:
    methods = ["bc", "visual", "motion", "shape", "language", "na-fusion", "collage"]
    ks = {
        "bc": 5,
        "visual": 12,
        "motion": 4,
        "shape": 9,
        "language": 9,
        "na-fusion": 10,
        "collage": 13,
    }
    return RunResults(
        name="one-seed",
        config_text="",
        config={},
        versions={},
        tasks=["window-open"],
        methods=methods,
        seeds=[0],
        evaluations=[_record("window-open", m, 0, ks[m], 20) for m in methods],
        weights=[
            TaskWeights(
                "window-open", 0, {"visual": 0.4, "motion": 0.1, "shape": 0.3, "language": 0.2}
            )
        ],
    )


def test_one_seed_header_names_seed_and_rollouts(tmp_path: Path) -> None:
    results = _one_seed(tmp_path)
    results.save(tmp_path)
    md_path, html_path = write_report(tmp_path)
    md, page = md_path.read_text(), html_path.read_text()
    for text in (md, page, format_table_text(results)):
        assert "1 seed (0) × 20 rollouts" in text
        assert "over seeds (0)" not in text
    # one seed: no std, just the mean and its interval (13 of 20: Wilson [43.3, 81.9])
    assert "| COLLAGE | **65.0 [43.3, 81.9]** | **65.0 [43.3, 81.9]** |" in md
    # weights (0.4, 0.1, 0.3, 0.2) against success (60, 20, 45, 45): ranks (4, 1, 3, 2)
    # and (4, 1, 2.5, 2.5): ρ = 4.5 / sqrt(5 · 4.5) = 0.95
    assert "| window-open | 0.40 | 0.10 | 0.30 | 0.20 | +0.95 |" in md
    # without the shape method, ρ is over three modalities and says which
    results.methods.remove("shape")
    results.evaluations = [r for r in results.evaluations if r.method != "shape"]
    results.save(tmp_path)
    md = write_report(tmp_path)[0].read_text()
    # (0.4, 0.1, 0.2) against (60, 20, 45): ranks agree, ρ = +1
    assert "| 0.20 | +1.00 (over visual, motion, language) |" in md


def test_report_of_an_old_results_json_without_per_episode_records(tmp_path: Path) -> None:
    results = _results(tmp_path)
    results.save(tmp_path)
    raw = json.loads((tmp_path / "results.json").read_text())
    del raw["statistics"]
    for r in raw["evaluations"]:
        del r["successes"], r["start_seeds"]
    (tmp_path / "results.json").write_text(json.dumps(raw))
    assert RunResults.load(tmp_path).statistics is None
    md_path, html_path = write_report(tmp_path)
    md = md_path.read_text()
    # the table and its intervals still come (from the rates and rollout counts)
    assert "**80.0 ± 10.0 [58.4, 91.9]**" in md and "n = 2 seeds (1, 2) × 10 rollouts" in md
    assert "no per-episode records" in md and "computed by the report" in md
    diffs = _md_section(md, "COLLAGE − each method")
    assert diffs["BC · episodes"] == ["–", "–", "–"] == diffs["Visual · seeds+episodes"]
    assert "no per-episode records" in html_path.read_text()


def test_partial_run_cells_say_their_own_n(tmp_path: Path) -> None:
    results = _results(tmp_path)
    results.evaluations = [r for r in results.evaluations if not (r.method == "bc" and r.seed == 2)]
    results.save(tmp_path)
    md = write_report(tmp_path)[0].read_text()
    bc = _md_section(md, "Success rate (%)")["BC"]
    assert bc[0] == "20.0 [5.7, 51.0] (n = 1 seed (1) × 10)"  # 2 of 10
    assert bc[2].endswith("] (1 seed (1))")  # the average over the seeds with every task
    assert "n = 2 seeds (1, 2) × 10 rollouts" in md
    assert _md_section(md, "COLLAGE − each method")["BC · episodes"][0].endswith("(n = 10)**")


def _overlaps(fig: object) -> list[str]:
    """Pairs of visible texts whose boxes overlap, and texts inside another pie."""
    from matplotlib.text import Text

    fig.canvas.draw()  # type: ignore[attr-defined]
    renderer = fig.canvas.get_renderer()  # type: ignore[attr-defined]
    texts = [
        t
        for t in fig.findobj(Text)  # type: ignore[attr-defined]
        if t.get_visible() and t.get_text().strip()
    ]
    boxes = [(t, t.get_window_extent(renderer)) for t in texts]
    bad = [
        f"{a.get_text()!r} / {b.get_text()!r}"
        for i, (a, ba) in enumerate(boxes)
        for b, bb in boxes[i + 1 :]
        if ba.overlaps(bb)
    ]
    for ax in fig.axes:  # type: ignore[attr-defined]
        for patch in ax.patches:
            pb = patch.get_window_extent(renderer)
            bad += [
                f"{t.get_text()!r} inside a wedge of another pie"
                for t, tb in boxes
                if t.axes is not ax and tb.overlaps(pb)
            ]
    return bad


def test_pie_labels_never_run_into_neighbours() -> None:
    from collage.experiment.report import composition_axes

    long = [
        "window-open",
        "handle-press-side",
        "button-press-topdown-wall",
        "button-press-topdown",
        "peg-insert-side",
        "handle-pull-side",
    ]
    comps = [
        Composition("button-press-topdown-wall", mod, dict(zip(long, counts, strict=True)))
        for mod, counts in (
            ("visual", (40, 30, 20, 4, 3, 3)),
            ("motion", (5, 5, 5, 30, 30, 25)),
            ("shape", (1, 1, 1, 1, 1, 95)),
            ("language", (17, 17, 17, 17, 16, 16)),
        )
    ]
    results = RunResults(
        "pies", "", {}, {}, ["button-press-topdown-wall"], [], [0], compositions=comps
    )
    fig = composition_axes(results, "button-press-topdown-wall")
    assert _overlaps(fig) == []
    legend = fig.legends[0]
    assert {t.get_text() for t in legend.get_texts()} == {*long, "others"}
    import matplotlib.pyplot as plt

    plt.close(fig)


def test_the_overlap_check_catches_slice_labels() -> None:
    # The former layout (names on the slices) fails the check the new one passes.
    from collage.experiment.report.figures import _pyplot

    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(6.0, 3.2))
    for ax in axes:
        ax.pie(
            [30, 30, 40],
            labels=["window-open", "button-press-topdown-wall", "others"],
            autopct="%1.0f%%",
            textprops={"fontsize": 7},
        )
    assert _overlaps(fig)
    plt.close(fig)


def test_weight_figure_task_names_do_not_overlap() -> None:
    from collage.experiment.report import weights_axes

    tasks = ["window-open", "handle-press-side", "button-press-topdown-wall"]
    fig = weights_axes(tasks, ["visual"], np.full((3, 1), 1.0))
    assert _overlaps(fig) == []
    import matplotlib.pyplot as plt

    plt.close(fig)


def test_fallback_weights_have_their_own_table_and_do_not_mix_into_collage(
    tmp_path: Path,
) -> None:
    import dataclasses

    from collage.experiment.report import weights_by_task
    from collage.experiment.stats import compute_statistics

    res = _results(tmp_path)
    fallback = TaskWeights(
        "door-lock-v3",
        1,
        {"visual": 0.1, "motion": 0.1, "shape": 0.1, "language": 0.1, "target": 0.6},
        method="collage-fallback",
    )
    res = dataclasses.replace(res, weights=[*res.weights, fallback])
    tasks, mods, mat = weights_by_task(res)
    assert "target" not in mods and mat[0, mods.index("visual")] == pytest.approx(0.5)
    tasks, mods, mat = weights_by_task(res, "collage-fallback")
    assert tasks == ["door-lock-v3"] and mat[0, mods.index("target")] == pytest.approx(0.6)
    stats = compute_statistics(res, resamples=200)
    assert all("target" not in w.modalities for w in stats.spearman)
    res.save(tmp_path)
    md, _ = write_report(tmp_path)
    text = md.read_text()
    assert "Weights with the candidate D_target (COLLAGE+T)" in text and "w_target" in text


def _with_curve(tmp_path: Path) -> RunResults:
    """The two-task run trained 600 steps, with snapshots at 200 and 400 (5 rollouts)."""
    import dataclasses

    results = _results(tmp_path)
    results.config = {"policy": {"train": {"steps": 600}}}
    results.evaluations = [dataclasses.replace(r, step=600) for r in results.evaluations]
    ks = {"bc": (4, 4), "visual": (1, 3), "collage": (2, 4)}  # successes at 200, 400
    results.curve = [
        dataclasses.replace(_record(t, m, s, ks[m][i], 5), step=step)
        for i, step in enumerate((200, 400))
        for t in results.tasks
        for m in results.methods
        for s in (1, 2)
    ]
    return results


def test_learning_curves_table_plot_and_differences_to_bc(tmp_path: Path) -> None:
    from collage.experiment.report import CURVES_PNG, fmt_cell

    results = _with_curve(tmp_path)
    results.save(tmp_path)
    stats = RunResults.load(tmp_path).statistics
    assert stats is not None and stats.curve_steps == (200, 400, 600)
    md_path, html_path = write_report(tmp_path)
    md = md_path.read_text()
    assert (tmp_path / "report" / CURVES_PNG).is_file() and f"]({CURVES_PNG})" in md
    part = md[md.index("## Learning curves") :]
    assert "checkpoint of one training of 600 steps" in part and "not a shorter run" in part
    assert "5 at step 200" in part and "10 at step 600" in part
    lock = part[part.index("### door-lock-v3") : part.index("### door-unlock-v3")]
    table = lock[: lock.index("Each method − BC")]
    rows = {
        r.split("|")[1].strip(): [c.strip() for c in r.split("|")[2:-1]]
        for r in table.splitlines()
        if r.startswith("| ")
    }
    # COLLAGE: 2 of 5 at step 200 on both seeds, 4 of 5 at 400; the final 9 and 7 of 10
    c200 = stats.curve_cell("collage", "door-lock-v3", 200)
    assert c200 is not None and c200.mean == pytest.approx(40.0) and c200.n == 10
    assert rows["COLLAGE"][0] == fmt_cell(c200)
    assert rows["COLLAGE"][2] == fmt_cell(stats.cell("collage", "door-lock-v3"))
    # COLLAGE − BC at step 200: (2 − 4) of 5 on both seeds → −40 points
    d = stats.curve_difference("collage", "door-lock-v3", 200)
    assert d is not None and d.mean == pytest.approx(-40.0)
    diff_rows = [r for r in lock.splitlines() if r.startswith("| COLLAGE")]
    assert any(f"{d.mean:+.1f} [{d.lo:+.1f}, {d.hi:+.1f}]" in r for r in diff_rows)
    assert "### Avg." in part and "Learning curves" in html_path.read_text()
    # a run without snapshots has no curve section
    (tmp_path / "plain").mkdir()
    plain = _results(tmp_path / "plain")
    plain.save(tmp_path / "plain")
    assert "Learning curves" not in write_report(tmp_path / "plain")[0].read_text()


def test_precision_table_beside_the_pies_and_its_rank(tmp_path: Path) -> None:
    from collage.experiment.precision import FROM_CONFIG, OWN_TASK, SetPrecision

    results = _results(tmp_path)
    assert "Retrieval precision" not in (
        results.save(tmp_path) and write_report(tmp_path)[0].read_text()
    )
    results.precision = [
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
            "door-lock-v3",
            "motion",
            ("door-open-v3",),
            FROM_CONFIG,
            100,
            10,
            3000,
            300,
            0.1,
            10 / 300,
            0.1,
        ),
        SetPrecision(
            "door-lock-v3", "shape", ("door-open-v3",), FROM_CONFIG, 0, 0, 3000, 300, None, 0.0, 0.1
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
    results.save(tmp_path)
    md_path, html_path = write_report(tmp_path)
    md = md_path.read_text()
    part = _md_section(md, "Retrieval precision (task labels)")
    assert "| door-lock-v3 | visual | door-open-v3 | 200 | 75.0% | 50.0% | 10.0% | 0.50 |" in md
    assert "| door-lock-v3 | shape | door-open-v3 | 0 | – | 0.0% | 10.0% | 0.10 |" in md
    assert "| door-unlock-v3 | visual | door-unlock-v3 (own task) | 50 | 100.0% |" in md
    assert "padding" in md and "Retrieval precision" in html_path.read_text()
    # door-lock: weights (0.5, 0.3) over two precisions: undefined; door-unlock: one
    assert part["door-lock-v3"][0].startswith("undefined: 2 modalities with precision")
    assert md.index("## Retrieved data by source task") < md.index("## Retrieval precision")


def test_offline_evaluation_in_the_report(tmp_path: Path) -> None:
    from collage.experiment.results import OfflineRecord

    res = RunResults("offline", "", {}, {}, ["door-lock"], ["bc", "visual"], [0])
    res.offline = [
        OfflineRecord("door-lock", m, 0, f, -4.0 + (m == "visual") + f / 10, -20.0, 0.5, 0.6, 30)
        for m in ("bc", "visual")
        for f in range(3)
    ]
    res.save(tmp_path)
    md_path, html_path = write_report(tmp_path)
    md, page = md_path.read_text(), html_path.read_text()
    assert "## Offline evaluation (held-out target demonstrations)" in md
    assert "leave-one-out over the 3 target demonstrations" in md
    assert "| Visual − BC | +1 [+1, +1] / [+1, +1] |" in md
    assert "| BC | -3.9 [" in md and "higher is better" in md
    assert "Offline evaluation" in page and "Visual − BC" in page


@pytest.mark.parametrize("text", ["[]", "null", "[1, 2]", '{"evaluations": [1]}'])
def test_report_of_a_results_json_that_is_not_an_object(
    tmp_path: Path, text: str, capsys: pytest.CaptureFixture[str]
) -> None:
    from collage.cli import main

    (tmp_path / "results.json").write_text(text)
    assert main(["report", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert "results.json: not a valid results file" in err


# --- results.json is untrusted input -----------------------------------------------------------

_MINIMAL = {
    "name": "x",
    "config_text": "",
    "config": {},
    "versions": {},
    "tasks": ["t"],
    "methods": ["bc"],
    "seeds": [1],
}


def _report_error(run: Path, doc: dict | str, capsys: pytest.CaptureFixture[str]) -> str:
    """`collage report run` on a generated results.json: exit 2 and its one stderr line."""
    from collage.cli import main

    run.mkdir(exist_ok=True)
    (run / "results.json").write_text(doc if isinstance(doc, str) else json.dumps(doc))
    assert main(["report", str(run)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert not (run / "report").exists()
    return err


@pytest.mark.parametrize(
    ("extra", "named"),
    [
        ({"previews": {"t": "../../../../etc/passwd"}}, "previews.t: '../../../../etc/passwd'"),
        ({"previews": {"t": "/etc/passwd"}}, "previews.t: '/etc/passwd'"),
        (
            {"policies": [{"task": "t", "method": "bc", "seed": 1, "checkpoint": "../other"}]},
            "policies[0].checkpoint: '../other'",
        ),
    ],
)
def test_a_path_outside_the_run_folder_is_refused(
    tmp_path: Path, extra: dict, named: str, capsys: pytest.CaptureFixture[str]
) -> None:
    err = _report_error(tmp_path / "run", {**_MINIMAL, **extra}, capsys)
    assert named in err and "lies outside the run folder" in err


def test_a_symlink_out_of_the_run_folder_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    outside = tmp_path / "secret.npz"
    (tmp_path / "elsewhere").mkdir()
    _results(tmp_path / "elsewhere")  # writes a real preview file there
    (tmp_path / "elsewhere" / "previews" / "door-lock-v3.npz").rename(outside)
    run = tmp_path / "run"
    (run / "previews").mkdir(parents=True)
    (run / "previews" / "t.npz").symlink_to(outside)
    err = _report_error(run, {**_MINIMAL, "previews": {"t": "previews/t.npz"}}, capsys)
    assert "previews.t: 'previews/t.npz' lies outside the run folder" in err
    # the same file inside the run folder, through a link that stays inside, is read
    outside.rename(run / "previews" / "real.npz")
    (run / "previews" / "t.npz").unlink()
    (run / "previews" / "t.npz").symlink_to("real.npz")
    write_report(run)
    assert (run / "report" / "matches-0-0.png").is_file()  # task 0, segment 0


@pytest.mark.parametrize(
    ("patch", "message"),
    [
        ({"tasks": 5}, "tasks: expected a list, got 5"),
        ({"seeds": ["1"]}, "seeds[0]: expected an integer, got '1'"),
        (
            {"evaluations": [{"task": "t", "method": "bc", "seed": 1, "success_rate": 0.5}]},
            "evaluations[0]: missing key 'episodes'",
        ),
        (
            {
                "evaluations": [
                    {"task": "t", "method": "bc", "seed": 1, "success_rate": "hi", "episodes": 2}
                ]
            },
            "evaluations[0].success_rate: expected a number, got 'hi'",
        ),
        (
            {"weights": [{"task": "t", "seed": 1, "weights": {"visual": [0.5]}}]},
            "weights[0].weights.visual: expected a number",
        ),
        ({"previews": {"t": 3}}, "previews.t: expected a string, got 3"),
    ],
)
def test_wrong_typed_fields_are_one_line(
    tmp_path: Path, patch: dict, message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    err = _report_error(tmp_path, {**_MINIMAL, **patch}, capsys)
    assert f"results.json: not a valid results file ({message}" in err, err


def test_a_results_json_nested_100000_deep_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    deep = "[" * 100_000 + "]" * 100_000
    err = _report_error(tmp_path, '{"name": "x", "config": ' + deep + "}", capsys)
    assert "results.json: not a valid results file (nested too deeply)" in err


def test_a_preview_that_is_not_one_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "previews").mkdir()
    (tmp_path / "previews" / "t.npz").write_text("not a zip")
    err = _report_error(tmp_path, {**_MINIMAL, "previews": {"t": "previews/t.npz"}}, capsys)
    assert "t.npz: not a readable preview file" in err


def test_single_modalities_in_hindsight_per_step(tmp_path: Path) -> None:
    """The weighted method against each target's best single modality, at every step."""
    results = _with_curve(tmp_path)
    results.save(tmp_path)
    md = write_report(tmp_path)[0].read_text()
    steps = [s for s in (200, 400, 600) if f"## Single modalities in hindsight (step {s})" in md]
    assert steps == [200, 400, 600]
    part = md[md.index("(step 600)") : md.index("## Modality weights")]
    rows = {
        tuple(c.strip() for c in r.split("|")[1:3]): [c.strip() for c in r.split("|")[3:-1]]
        for r in part.splitlines()
        if r.startswith("| ") and not r.startswith("| Task")
    }
    stats = RunResults.load(tmp_path).statistics
    assert stats is not None
    d = next(
        d
        for d in stats.hindsight_differences
        if d.step == 600 and d.task == "door-unlock-v3" and d.other == "oracle"
    )
    assert d.reference == "collage" and d.mean == pytest.approx(-10.0)
    assert (
        rows[("door-unlock-v3", "Visual")][1]
        == f"{d.mean:+.1f} [{d.seeds_lo:+.1f}, {d.seeds_hi:+.1f}]"
    )
    assert ("Avg.", "per-target oracle") in rows and ("Avg.", "Visual (best on average)") in rows
