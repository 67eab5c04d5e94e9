"""Learning curves (runs with `[eval].at_steps`): success and − BC tables per step."""

from __future__ import annotations

import html
from collections.abc import Sequence

from collage.experiment.report.figures import CURVES_PNG, Figure
from collage.experiment.report.format import (
    _html_table,
    _label,
    _md_table,
    fmt_cell,
    fmt_seeds_interval,
)
from collage.experiment.report.success import difference_rows
from collage.experiment.results import (
    RunResults,
)
from collage.experiment.stats import (
    AVERAGE,
    Statistics,
)


def final_steps(results: RunResults, stats: Statistics) -> int:
    """[policy.train].steps of the run (the curve's last point)."""
    train = results.config.get("policy", {}).get("train", {}) if results.config else {}
    steps = train.get("steps") if isinstance(train, dict) else None
    return int(steps) if isinstance(steps, int) else max(stats.curve_steps, default=0)


def curve_caption(results: RunResults, stats: Statistics) -> str:
    pct = f"{100 * stats.confidence:.0f}%"
    total = final_steps(results, stats)
    per = sorted(
        {
            (c.step, c.rollouts_per_seed)
            for c in stats.curve
            if c.task != AVERAGE and c.rollouts_per_seed is not None
        }
    )
    rollouts = ", ".join(f"{n} at step {s:,}" for s, n in per)
    return (
        f"Success rate (%) against training steps. Every point is a checkpoint of one "
        f"training of {total:,} steps whose learning-rate schedule (warm-up and decay) "
        f"spans all {total:,} steps, evaluated at that step: not a shorter run, which "
        "would have decayed its learning rate by then. Rollouts per training seed: "
        f"{rollouts or 'varying'}. Cell: mean ± std over seeds [{pct} Wilson interval over "
        f"the pooled rollouts]; row · seeds+episodes: the {pct} hierarchical bootstrap "
        "interval (training seeds, then episodes). Below each: every method − BC at each "
        "step, paired as the table above."
    )


def curve_rows(
    results: RunResults, stats: Statistics, task: str, *, markdown: bool
) -> list[list[str]]:
    """Two rows per method (Wilson, seeds+episodes), one column per step, on `task`."""
    e = (lambda x: x) if markdown else html.escape
    rows = []
    for m in results.methods:
        cells = [stats.curve_cell(m, task, step) for step in stats.curve_steps]
        if not any(cells):
            continue
        rows.append([e(_label(m)), *(e(fmt_cell(c)) for c in cells)])
        rows.append(
            [
                e(f"{_label(m)} · seeds+episodes"),
                *(
                    e(
                        "–"
                        if c is None
                        else fmt_seeds_interval(c.seeds_lo, c.seeds_hi, signed=False)
                    )
                    for c in cells
                ),
            ]
        )
    return rows


def _curve_blocks(
    results: RunResults, stats: Statistics, *, markdown: bool
) -> list[tuple[str, list[list[str]], list[list[str]], list[str]]]:
    """(column, success rows, − BC rows, reasons) per task and the average."""
    blocks = []
    for task in (*results.tasks, AVERAGE):
        rows = curve_rows(results, stats, task, markdown=markdown)
        if not rows:
            continue
        mine = [d for d in stats.curve_differences if d.task == task]
        diff, reasons = difference_rows(
            results,
            stats,
            markdown=markdown,
            reference="bc",
            differences=mine,
            columns=stats.curve_steps,
        )
        blocks.append((task, rows, diff, reasons))
    return blocks


def md_curves(results: RunResults, stats: Statistics, figures: Sequence[Figure] = ()) -> list[str]:
    blocks = _curve_blocks(results, stats, markdown=True)
    if not blocks:
        return []
    steps = [f"step {s:,}" for s in stats.curve_steps]
    out = ["", "## Learning curves", "", curve_caption(results, stats)]
    if any(f.name == CURVES_PNG for f in figures):
        out += ["", f"![success against training steps]({CURVES_PNG})"]
    for task, rows, diff, reasons in blocks:
        out += ["", f"### {task}", "", _md_table(["Method", *steps], rows)]
        if diff:
            out += ["", f"Each method − BC (percentage points), {task}:", ""]
            out += [_md_table(["Method", *steps], diff)]
            out += [*(["", *(f"- –: {r}" for r in reasons)] if reasons else [])]
    return out


def html_curves(results: RunResults, stats: Statistics) -> list[str]:
    e = html.escape
    blocks = _curve_blocks(results, stats, markdown=False)
    if not blocks:
        return []
    steps = [f"step {s:,}" for s in stats.curve_steps]
    parts = ["<h2>Learning curves</h2>", f"<p>{e(curve_caption(results, stats))}</p>"]
    for task, rows, diff, reasons in blocks:
        parts += [f"<h3>{e(task)}</h3>", _html_table(["Method", *steps], rows)]
        if diff:
            parts.append(f"<p>Each method − BC (percentage points), {e(task)}:</p>")
            parts.append(_html_table(["Method", *steps], diff))
            if reasons:
                parts.append("<ul>" + "".join(f"<li>–: {e(r)}</li>" for r in reasons) + "</ul>")
    return parts
