"""Table 1 (success rate per task × method, best in bold, seeds+episodes intervals) and
the paired differences per reference (COLLAGE − each method, each method − BC)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from collage.experiment.report.format import (
    _label,
    _odd_n,
    fmt_cell,
    fmt_difference,
    fmt_seeds_interval,
    n_text,
    sample_size,
    statistics_of,
)
from collage.experiment.report.tables import Cell, Table, table
from collage.experiment.results import (
    RunResults,
)
from collage.experiment.stats import (
    AVERAGE,
    CellStats,
    PairedDifference,
    Statistics,
)


@dataclass(frozen=True)
class SuccessTable:
    """Rows = methods, columns = tasks + "Avg."; `best[c]` = row indices in bold."""

    columns: tuple[str, ...]
    rows: tuple[str, ...]
    labels: tuple[str, ...]
    cells: tuple[tuple[CellStats | None, ...], ...]
    best: tuple[frozenset[int], ...]


def success_table(results: RunResults, stats: Statistics | None = None) -> SuccessTable:
    """Table 1: success rate (%) per task and method, from `collage.experiment.stats`.

    The average column averages a seed's success over all tasks first, then takes mean
    ± std over seeds, so its std is the spread of the benchmark score, as in the paper.
    """
    stats = stats or statistics_of(results)
    methods = [m for m in results.methods if any(c.method == m for c in stats.cells)]
    columns = (*results.tasks, AVERAGE)
    cells = [tuple(stats.cell(m, t) for t in columns) for m in methods]
    best: list[frozenset[int]] = []
    for c in range(len(columns)):
        means = [row[c].mean for row in cells if row[c] is not None]
        if not means:
            best.append(frozenset())
            continue
        top = max(means)
        best.append(
            frozenset(
                i for i, row in enumerate(cells) if row[c] is not None and row[c].mean >= top - 1e-9
            )
        )
    labels = tuple(_label(m) for m in methods)
    return SuccessTable(columns, tuple(methods), labels, tuple(cells), tuple(best))


def success_section(results: RunResults, stats: Statistics) -> Table:
    """Table 1 with its caption and notes: per method a row of cells (best in bold, a
    cell whose n differs from the caption's says its own) and its seeds+episodes row."""
    t = success_table(results, stats)
    rows: list[list[str | Cell]] = []
    for i, label in enumerate(t.labels):
        row: list[str | Cell] = [label]
        for c, cell in enumerate(t.cells[i]):
            extra = _odd_n(results, stats, cell) if cell is not None else ""
            row.append(Cell(fmt_cell(cell) + extra, bold=i in t.best[c]))
        rows += [row, seeds_row(label, t.cells[i])]
    return table(
        ["Method", *t.columns],
        rows,
        title="Success rate (%)",
        caption=success_caption(results, stats) if t.rows else "",
        notes=_stats_notes(results, stats),
    )


def seeds_row(label: str, cells: Sequence[CellStats | None]) -> list[str | Cell]:
    """A method's seeds+episodes intervals, the row under its Table 1 row."""
    return [
        f"{label} · seeds+episodes",
        *(
            "–" if c is None else fmt_seeds_interval(c.seeds_lo, c.seeds_hi, signed=False)
            for c in cells
        ),
    ]


def success_caption(results: RunResults, stats: Statistics) -> str:
    pct = f"{100 * stats.confidence:.0f}%"
    return (
        f"n = {n_text(results, stats)} per cell. Cell: mean ± std over seeds (population "
        f"std, ddof=0; none for one seed) [{pct} Wilson score interval of the success "
        "proportion over the n rollouts pooled over seeds]. Avg.: each seed's mean over "
        "the tasks, then mean ± std over seeds; its interval pools every task's rollouts. "
        "Best mean per column in bold. Row · seeds+episodes: the success rate's "
        f"{pct} hierarchical bootstrap interval (training seeds resampled, then the "
        "episodes within each drawn seed; within each task for Avg.): what another "
        "training seed would give, not only the rollout noise."
    )


def difference_title(stats: Statistics, reference: str) -> str:
    """ "COLLAGE − each method" / "each method − BC": the way round its rows are."""
    d = next((d for d in stats.differences if d.reference == reference), None)
    ahead = d is None or d.minuend == reference
    return f"{_label(reference)} − each method" if ahead else f"Each method − {_label(reference)}"


def difference_caption(results: RunResults, stats: Statistics, reference: str = "collage") -> str:
    pct = f"{100 * stats.confidence:.0f}%"
    seeds, per = sample_size(results, stats)
    units = f"{len(seeds) * per}" if per is not None else "seeds × rollouts"
    return (
        f"{difference_title(stats, reference)}, success rate in percentage points, "
        f"paired by (training seed, evaluation episode): episode e of every method starts "
        f"from the same simulator state. n = {units} paired units per task "
        f"({n_text(results, stats)}). Row · episodes: mean difference [{pct} "
        f"percentile bootstrap interval, {stats.bootstrap_resamples:,} resamples of the "
        f"paired units within each task, generator seed {stats.bootstrap_seed}]: the rollout "
        "noise of the policies this run trained. Row · seeds+episodes: the same mean "
        f"[{pct} hierarchical bootstrap: the training seeds resampled, then the episodes "
        "within each drawn seed], which also counts what another training seed would give; "
        "claims rest on it. Avg.: the mean over tasks, each resample drawn within every "
        "task (stratified). Bold: the row's interval excludes 0."
    )


def difference_rows(
    results: RunResults,
    stats: Statistics,
    *,
    reference: str = "collage",
    differences: Sequence[PairedDifference] | None = None,
    columns: Sequence[str] = (),
) -> tuple[list[list[str | Cell]], list[str]]:
    """Two rows per other method (episodes, seeds+episodes) of `reference`'s table, and
    the reasons of the cells left undefined. `differences`/`columns`: another set of
    rows (a curve's steps as columns) instead of the final policies' per task."""
    seeds, per = sample_size(results, stats)
    mine = [
        d
        for d in (stats.differences if differences is None else differences)
        if d.reference == reference
    ]
    others = [m for m in results.methods if any(d.other == m for d in mine)]
    columns = tuple(columns) or (*results.tasks, AVERAGE)
    rows: list[list[str | Cell]] = []
    reasons: list[str] = []
    for b in others:
        row: list[str | Cell] = [f"{_label(b)} · episodes"]
        hier: list[str | Cell] = [f"{_label(b)} · seeds+episodes"]
        for c in columns:
            d = next(
                (
                    d
                    for d in mine
                    if d.other == b and (d.step == c if differences is not None else d.task == c)
                ),
                None,
            )
            text = fmt_difference(d)
            if d is not None and d.note and d.note not in reasons:
                reasons.append(d.note)
            if (
                d is not None
                and d.mean is not None
                and d.task != AVERAGE
                and per is not None
                and differences is None
                and d.units != len(seeds) * per
            ):
                text += f" (n = {d.units})"
            row.append(Cell(text, bold=d is not None and d.excludes_zero))
            htext = "–" if d is None else fmt_seeds_interval(d.seeds_lo, d.seeds_hi)
            if d is not None and d.mean is not None and d.seeds != len(seeds):
                htext += f" ({d.seeds} seed{'' if d.seeds == 1 else 's'})"
            hier.append(Cell(htext, bold=d is not None and d.seeds_excludes_zero))
        rows += [row, hier]
    return rows, reasons


def difference_tables(results: RunResults, stats: Statistics) -> list[Table]:
    """One table per reference (COLLAGE − each method, each method − BC), its undefined
    cells' reasons as notes."""
    out = []
    for ref in stats.references:
        rows, reasons = difference_rows(results, stats, reference=ref)
        if rows:
            out.append(
                table(
                    ["Method", *results.tasks, AVERAGE],
                    rows,
                    title=f"{difference_title(stats, ref)} (percentage points)",
                    caption=difference_caption(results, stats, ref),
                    notes=[f"–: {r}" for r in reasons],
                )
            )
    return out


def _stats_notes(results: RunResults, stats: Statistics) -> list[str]:
    notes = list(stats.notes)
    if results.statistics is None:
        notes.append(
            "Statistics computed by the report: results.json has none of this "
            "version (written by an older collage)."
        )
    if results.evaluations and not any(r.successes for r in results.evaluations):
        notes.append(
            "results.json has no per-episode records (written by an older "
            "collage), so the paired differences cannot be computed; the "
            "intervals come from each record's success rate and rollout count. Running "
            "the same `collage run` again reuses every stage from the cache and records them."
        )
    return notes
