"""Every single modality in hindsight: per target its best single-modality method (the
oracle's pick), the one best on the average, and each weighted method against both, at
every evaluated step; with ρ between the weights and single-modality success there.
Do the weights pick what helps? This is the table that says."""

from __future__ import annotations

from collage.experiment.report.format import _label, fmt_cell, fmt_rho
from collage.experiment.report.tables import Cell, Table, table
from collage.experiment.results import RunResults
from collage.experiment.stats import (
    AVERAGE,
    BEST_SINGLE,
    ORACLE,
    PairedDifference,
    Statistics,
)


def hindsight_caption(stats: Statistics) -> str:
    pct = f"{100 * stats.confidence:.0f}%"
    return (
        "Chosen in hindsight, by mean success at that step: per target its best "
        "single-modality method (the oracle's pick; the average of the picks is the "
        "per-target oracle, an upper line no method can know in advance), and on the "
        "average the single modality best over all targets. Cell: success (%), mean ± std "
        f"over seeds [{pct} Wilson interval]. Each weighted method − it, in points, paired "
        f"by seed and episode, with the {pct} seeds+episodes interval (training seeds, then "
        "episodes; with one seed: episodes only); bold where it excludes 0. ρ: Spearman "
        "between COLLAGE's weights and single-modality success at that step."
    )


def _difference(d: PairedDifference | None) -> Cell:
    if d is None or d.mean is None:
        return Cell("–" if d is None else (d.note or "–"))
    lo, hi, excludes = d.deciding(d.seeds > 1 and d.seeds_lo is not None)
    if lo is None or hi is None:
        return Cell(f"{d.mean:+.1f}")
    return Cell(f"{d.mean:+.1f} [{lo:+.1f}, {hi:+.1f}]", bold=excludes)


def hindsight_tables(results: RunResults, stats: Statistics) -> list[Table]:
    """One table per step with a hindsight pick: a row per target, then the oracle and the
    best-on-average single modality on the average."""
    out = []
    steps = sorted({h.step for h in stats.hindsight})
    weighted = list(dict.fromkeys(d.reference for d in stats.hindsight_differences))
    for i, step in enumerate(steps):
        picks = {h.task: h.best for h in stats.hindsight if h.step == step}
        cell = {(c.method, c.task): c for c in stats.hindsight_cells if c.step == step}
        diff = {
            (d.reference, d.other, d.task): d for d in stats.hindsight_differences if d.step == step
        }
        ranks = {r.task: r for r in stats.curve_spearman if r.step == step}
        rows: list[list[str | Cell]] = []
        for task in (t for t in results.tasks if t in picks):
            rows.append(
                [
                    task,
                    _label(picks[task]),
                    fmt_cell(cell.get((ORACLE, task))),
                    *(_difference(diff.get((w, ORACLE, task))) for w in weighted),
                    fmt_rho(ranks.get(task)),
                ]
            )
        if AVERAGE in picks:
            for pseudo, name in (
                (ORACLE, "per-target oracle"),
                (BEST_SINGLE, f"{_label(picks[AVERAGE])} (best on average)"),
            ):
                rows.append(
                    [
                        AVERAGE,
                        name,
                        fmt_cell(cell.get((pseudo, AVERAGE))),
                        *(_difference(diff.get((w, pseudo, AVERAGE))) for w in weighted),
                        "",
                    ]
                )
        title = "Single modalities in hindsight" + (f" (step {step:,})" if step else "")
        out.append(
            table(
                [
                    "Task",
                    "single modality",
                    "success",
                    *(f"{_label(w)} − it" for w in weighted),
                    "ρ(weights, success)",
                ],
                rows,
                title=title,
                caption="" if i else hindsight_caption(stats),
            )
        )
    return out
