"""Learning curves (runs with `[eval].at_steps`): success and − BC tables per step."""

from __future__ import annotations

from collage.experiment.report.format import (
    _label,
    fmt_cell,
    fmt_seeds_interval,
)
from collage.experiment.report.success import difference_rows
from collage.experiment.report.tables import Table, table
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


def curve_rows(results: RunResults, stats: Statistics, task: str) -> list[list[str]]:
    """Two rows per method (Wilson, seeds+episodes), one column per step, on `task`."""
    rows = []
    for m in results.methods:
        cells = [stats.curve_cell(m, task, step) for step in stats.curve_steps]
        if not any(cells):
            continue
        rows.append([_label(m), *(fmt_cell(c) for c in cells)])
        rows.append(
            [
                f"{_label(m)} · seeds+episodes",
                *(
                    "–" if c is None else fmt_seeds_interval(c.seeds_lo, c.seeds_hi, signed=False)
                    for c in cells
                ),
            ]
        )
    return rows


def curve_tables(results: RunResults, stats: Statistics) -> list[tuple[Table, Table]]:
    """Per task and the average: its success table (titled by the task) and its − BC
    table (an empty Table where nothing pairs)."""
    out = []
    steps = [f"step {s:,}" for s in stats.curve_steps]
    for task in (*results.tasks, AVERAGE):
        rows = curve_rows(results, stats, task)
        if not rows:
            continue
        mine = [d for d in stats.curve_differences if d.task == task]
        diff, reasons = difference_rows(
            results, stats, reference="bc", differences=mine, columns=stats.curve_steps
        )
        out.append(
            (
                table(["Method", *steps], rows, title=task),
                table(
                    ["Method", *steps],
                    diff,
                    caption=f"Each method − BC (percentage points), {task}:",
                    notes=[f"–: {r}" for r in reasons],
                ),
            )
        )
    return out
