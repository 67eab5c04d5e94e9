"""`collage report RUN_DIR`: the paper's tables and figures for one run, in Markdown and HTML.

Reads only `results.json` and `previews/` (collage.experiment.results). Writes
`report/report.md` (figures as PNG files beside it) and `report/report.html` (one
self-contained file, figures embedded as base64 PNGs).

Contents: success rate per task × method, mean ± std over seeds with a 95% interval over
the pooled rollouts and the n it rests on, best in bold, and a seeds+episodes row (Table
1); which method to deploy per task and on the average, ranked by rollout success (else
by the held-out log-likelihood), the methods not separated from the best named, and the
policy's folder; per reference (COLLAGE − each method, each method − BC) the paired
differences with the episodes and the seeds+episodes bootstrap intervals; learning
curves (runs with `[eval].at_steps`: a plot, success and − BC tables per step); modality
weights per task with the Spearman correlation between weights and single-modality
success (table and bar chart, the weights figure), each set's reference score beside its
weight with the scores' spread against T and a warning (with a T that spreads them) for
one-hot or uniform weights; make-up of each retrieved set by source task (pie charts,
the retrieved-data distribution figure), by source dataset and embodiment (warned where
another robot's data is drawn) and, where the run knows the relevant prior tasks, each
set's precision, recall and chance with ρ(weights, precision); a target segment's frames
beside its top matches per retrieved set; run metadata. Every statistic comes from
`collage.experiment.stats`, as stored in results.json (computed here only for files
written before it was stored).
"""

from __future__ import annotations

import base64
import html
import io
import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from collage.atomic import atomic_dir
from collage.experiment.methods import METHODS
from collage.experiment.precision import OWN_TASK
from collage.experiment.results import (
    Composition,
    PolicyRef,
    PreviewMatch,
    RunResults,
    TaskWeights,
)
from collage.experiment.stats import (
    AVERAGE,
    OFFLINE_METRICS,
    CellStats,
    PairedDifference,
    PrecisionRank,
    Ranking,
    Statistics,
    WeightRank,
    compute_statistics,
)
from collage.weighting import SPREAD_LARGEST, temperature_for

REPORT_DIR = "report"
OTHERS_FRACTION = 0.10  # the paper groups source tasks under 10% as "others"


@dataclass(frozen=True)
class SuccessTable:
    """Rows = methods, columns = tasks + "Avg."; `best[c]` = row indices in bold."""

    columns: tuple[str, ...]
    rows: tuple[str, ...]
    labels: tuple[str, ...]
    cells: tuple[tuple[CellStats | None, ...], ...]
    best: tuple[frozenset[int], ...]


def statistics_of(results: RunResults) -> Statistics:
    """The statistics results.json carries, or (older files, unsaved results) computed."""
    return results.statistics if results.statistics is not None else compute_statistics(results)


def _label(method: str) -> str:
    return METHODS[method].label if method in METHODS else method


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


def sample_size(results: RunResults, stats: Statistics) -> tuple[tuple[int, ...], int | None]:
    """(seeds, rollouts per seed) most cells have: the n a table's caption states."""
    cells = [c for c in stats.cells if c.task != AVERAGE]
    common = Counter((c.seeds, c.rollouts_per_seed) for c in cells).most_common(1)
    if not common:
        return tuple(results.seeds), None
    return common[0][0]


def _seeds_text(seeds: Sequence[int]) -> str:
    return f"{len(seeds)} seed{'' if len(seeds) == 1 else 's'} ({', '.join(map(str, seeds))})"


def n_text(results: RunResults, stats: Statistics) -> str:
    """ "3 seeds (0, 1, 2) × 20 rollouts": what every cell's n is, unless it says otherwise."""
    seeds, per = sample_size(results, stats)
    return _seeds_text(seeds) + (f" × {per} rollouts" if per is not None else " × varying rollouts")


def _odd_n(results: RunResults, stats: Statistics, cell: CellStats) -> str:
    """ " (n = 1 × 20)" for a cell whose n differs from the caption's (a partial run)."""
    seeds, per = sample_size(results, stats)
    if cell.task == AVERAGE:  # its rollouts per seed are every task's
        return "" if cell.seeds == seeds else f" ({_seeds_text(cell.seeds)})"
    if (cell.seeds, cell.rollouts_per_seed) == (seeds, per):
        return ""
    return f" (n = {_seeds_text(cell.seeds)} × {cell.rollouts_per_seed or 'varying'})"


def fmt_cell(cell: CellStats | None) -> str:
    """ "mean ± std [lo, hi]" (one seed: "mean [lo, hi]"), percent with one decimal."""
    if cell is None:
        return "–"
    mean = f"{cell.mean:.1f} ± {cell.std:.1f}" if len(cell.seeds) > 1 else f"{cell.mean:.1f}"
    return f"{mean} [{cell.lo:.1f}, {cell.hi:.1f}]"


def _fmt_cell(cell: CellStats | None, bold: bool, *, markdown: bool, extra: str = "") -> str:
    text = fmt_cell(cell) + (extra if cell is not None else "")
    if not bold:
        return text if markdown else html.escape(text)
    return f"**{text}**" if markdown else f"<b>{html.escape(text)}</b>"


def _md_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(out)


def _html_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    head = "".join(f"<th>{h}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _success_rows(
    results: RunResults, stats: Statistics, table: SuccessTable, *, markdown: bool
) -> list[list[str]]:
    rows = []
    for i, label in enumerate(table.labels):
        cells = []
        for c in range(len(table.columns)):
            cell = table.cells[i][c]
            extra = _odd_n(results, stats, cell) if cell is not None else ""
            cells.append(_fmt_cell(cell, i in table.best[c], markdown=markdown, extra=extra))
        rows.append([label if markdown else html.escape(label), *cells])
        rows.append(seeds_row(label, table.cells[i], markdown=markdown))
    return rows


def seeds_row(label: str, cells: Sequence[CellStats | None], *, markdown: bool) -> list[str]:
    """A method's seeds+episodes intervals, the row under its Table 1 row."""
    e = (lambda x: x) if markdown else html.escape
    return [
        e(f"{label} · seeds+episodes"),
        *(
            e("–" if c is None else fmt_seeds_interval(c.seeds_lo, c.seeds_hi, signed=False))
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


def fmt_difference(d: PairedDifference | None) -> str:
    """ "+12.5 [3.0, 22.5]" percentage points; "–" where it is undefined."""
    if d is None or d.mean is None or d.lo is None or d.hi is None:
        return "–"
    return f"{d.mean:+.1f} [{d.lo:+.1f}, {d.hi:+.1f}]"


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


def fmt_seeds_interval(lo: float | None, hi: float | None, signed: bool = True) -> str:
    if lo is None or hi is None:
        return "–"
    return f"[{lo:+.1f}, {hi:+.1f}]" if signed else f"[{lo:.1f}, {hi:.1f}]"


def _bold(text: str, bold: bool, markdown: bool) -> str:
    if not bold:
        return text
    return f"**{text}**" if markdown else f"<b>{text}</b>"


def difference_rows(
    results: RunResults,
    stats: Statistics,
    *,
    markdown: bool,
    reference: str = "collage",
    differences: Sequence[PairedDifference] | None = None,
    columns: Sequence[str] = (),
) -> tuple[list[list[str]], list[str]]:
    """Two rows per other method (episodes, seeds+episodes) of `reference`'s table, and
    the reasons of the cells left undefined. `differences`/`columns`: another set of
    rows (a curve's steps as columns) instead of the final policies' per task."""
    e = (lambda x: x) if markdown else html.escape
    seeds, per = sample_size(results, stats)
    mine = [
        d
        for d in (stats.differences if differences is None else differences)
        if d.reference == reference
    ]
    others = [m for m in results.methods if any(d.other == m for d in mine)]
    columns = tuple(columns) or (*results.tasks, AVERAGE)
    rows, reasons = [], []
    for b in others:
        row, hier = [e(f"{_label(b)} · episodes")], [e(f"{_label(b)} · seeds+episodes")]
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
            row.append(_bold(e(text), d is not None and d.excludes_zero, markdown))
            htext = "–" if d is None else fmt_seeds_interval(d.seeds_lo, d.seeds_hi)
            if d is not None and d.mean is not None and d.seeds != len(seeds):
                htext += f" ({d.seeds} seed{'' if d.seeds == 1 else 's'})"
            hier.append(_bold(e(htext), d is not None and d.seeds_excludes_zero, markdown))
        rows += [row, hier]
    return rows, reasons


def md_differences(results: RunResults, stats: Statistics) -> list[str]:
    """One section per reference (COLLAGE − each method, each method − BC)."""
    out: list[str] = []
    for ref in stats.references:
        rows, reasons = difference_rows(results, stats, markdown=True, reference=ref)
        if not rows:
            continue
        out += ["", f"## {difference_title(stats, ref)} (percentage points)", ""]
        out += [difference_caption(results, stats, ref), ""]
        out += [_md_table(["Method", *results.tasks, AVERAGE], rows)]
        out += [*(["", *(f"- –: {r}" for r in reasons)] if reasons else [])]
    return out


def html_differences(results: RunResults, stats: Statistics) -> list[str]:
    e = html.escape
    parts: list[str] = []
    for ref in stats.references:
        rows, reasons = difference_rows(results, stats, markdown=False, reference=ref)
        if not rows:
            continue
        parts.append(f"<h2>{e(difference_title(stats, ref))} (percentage points)</h2>")
        parts.append(f"<p>{e(difference_caption(results, stats, ref))}</p>")
        header = ["Method", *(e(c) for c in (*results.tasks, AVERAGE))]
        parts.append(_html_table(header, rows))
        if reasons:
            parts.append("<ul>" + "".join(f"<li>–: {e(r)}</li>" for r in reasons) + "</ul>")
    return parts


# --- retrieval precision ----------------------------------------------------------------------


PRECISION_CAPTION = (
    "Per target and retrieved set, against the prior tasks relevant to the target "
    "([data].relevant; else the target's own task, where the prior holds episodes of it: "
    '"own task"). Frames: the set\'s distinct prior frames (matched spans before the '
    "windows' padding, each frame once however many matches cover it). Precision: the "
    "share of them from relevant tasks; recall: the share of the prior's relevant frames "
    "the set holds; chance: the relevant share of the prior's frames (a random draw's "
    "precision). w: COLLAGE's weight of that modality (mean over seeds). A task label "
    "says what an episode demonstrates, not whether it helps the target."
)


def _share(x: float | None) -> str:
    return "–" if x is None else f"{100 * x:.1f}%"


def precision_rows(results: RunResults, *, markdown: bool) -> list[list[str]]:
    e = (lambda x: x) if markdown else html.escape
    tasks, mods, mat = weights_by_task(results)
    rows = []
    for p in results.precision:
        w = (
            _fmt_weight(mat[tasks.index(p.task), mods.index(p.retrieval)])
            if p.task in tasks and p.retrieval in mods
            else "–"
        )
        relevant = ", ".join(p.relevant) + (" (own task)" if p.source == OWN_TASK else "")
        rows.append(
            [
                e(p.task),
                e(p.retrieval),
                e(relevant),
                str(p.frames),
                _share(p.precision),
                _share(p.recall),
                _share(p.chance),
                w,
            ]
        )
    return rows


_PRECISION_HEADER = [
    "Target",
    "Retrieved set",
    "relevant tasks",
    "frames",
    "precision",
    "recall",
    "chance",
    "w (COLLAGE)",
]


def fmt_precision_rho(r: PrecisionRank) -> str:
    if r.rho is None:
        return r.note or "undefined"
    return f"{r.rho:+.2f} (over {', '.join(r.modalities)})"


def md_precision(results: RunResults, stats: Statistics) -> list[str]:
    rows = precision_rows(results, markdown=True)
    if not rows:
        return []
    out = ["", "## Retrieval precision (task labels)", "", PRECISION_CAPTION, ""]
    out += [_md_table(_PRECISION_HEADER, rows)]
    if stats.precision_ranks:
        out += [
            "",
            "Spearman ρ between COLLAGE's weights and the precision of each "
            "modality's set (ties: average ranks; undefined, not 0, when fewer than 3 "
            "modalities pair up or either side is constant):",
            "",
        ]
        out += [
            _md_table(
                ["Target", "ρ (weights, precision)"],
                [[r.task, fmt_precision_rho(r)] for r in stats.precision_ranks],
            )
        ]
    return out


def html_precision(results: RunResults, stats: Statistics) -> list[str]:
    e = html.escape
    rows = precision_rows(results, markdown=False)
    if not rows:
        return []
    parts = [
        "<h2>Retrieval precision (task labels)</h2>",
        f"<p>{e(PRECISION_CAPTION)}</p>",
        _html_table(_PRECISION_HEADER, rows),
    ]
    if stats.precision_ranks:
        parts.append(
            "<p>Spearman ρ between COLLAGE's weights and the precision of each modality's set.</p>"
        )
        parts.append(
            _html_table(
                ["Target", "ρ (weights, precision)"],
                [[e(r.task), e(fmt_precision_rho(r))] for r in stats.precision_ranks],
            )
        )
    return parts


# --- learning curves --------------------------------------------------------------------------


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


CURVES_PNG = "curves.png"

# --- offline evaluation ---------------------------------------------------------------

_OFFLINE_TITLES = {
    "log_likelihood": "held-out log-likelihood of the first action (nats, higher is better)",
    "log_likelihood_chunk": "held-out log-likelihood of the action chunk (nats, higher is better)",
    "mse": "squared error of the executed first action (raw units², lower is better)",
    "mse_chunk": "squared error over the action chunk (raw units², lower is better)",
}


def offline_caption(results: RunResults, stats: Statistics) -> str:
    folds = len({r.fold for r in results.offline})
    return (
        f"Offline evaluation on held-out target demonstrations: leave-one-out over the "
        f"{folds} target demonstrations, each fold's segments, retrieval, weights and "
        f"policies from the other {folds - 1}, scored on the one left out (raw action "
        f"units, mean over its window anchors). Cells: mean over folds and training seeds "
        f"{_seeds_text(results.seeds)} [{stats.confidence:.0%} bootstrap interval over "
        "seeds, then folds]; differences: method − BC paired by seed and fold, [over "
        "folds] / [over seeds+folds]."
    )


def _fmt_num(x: float | None, signed: bool = False) -> str:
    if x is None:
        return "–"
    return f"{x:+.3g}" if signed else f"{x:.3g}"


def offline_blocks(
    results: RunResults, stats: Statistics
) -> list[tuple[str, list[str], list[list[str]], list[list[str]]]]:
    """Per metric: (title, columns, cell rows, difference rows)."""
    if not stats.offline:
        return []
    columns = [t for t in (*results.tasks, AVERAGE) if any(c.task == t for c in stats.offline)]
    methods = [m for m in results.methods if any(c.method == m for c in stats.offline)]
    out = []
    for metric in OFFLINE_METRICS:
        cells = {(c.method, c.task): c for c in stats.offline if c.metric == metric}
        rows = [
            [
                _label(m),
                *(
                    f"{_fmt_num(c.mean)} [{_fmt_num(c.lo)}, {_fmt_num(c.hi)}]"
                    if (c := cells.get((m, t)))
                    else "–"
                    for t in columns
                ),
            ]
            for m in methods
        ]
        diffs = {(d.other, d.task): d for d in stats.offline_differences if d.metric == metric}
        drows = []
        for m in methods:
            if m == "bc":
                continue
            row = [f"{_label(m)} − BC"]
            for t in columns:
                d = diffs.get((m, t))
                row.append(
                    "–"
                    if d is None or d.mean is None
                    else f"{_fmt_num(d.mean, True)} [{_fmt_num(d.lo, True)}, "
                    f"{_fmt_num(d.hi, True)}] / [{_fmt_num(d.seeds_lo, True)}, "
                    f"{_fmt_num(d.seeds_hi, True)}]"
                )
            drows.append(row)
        out.append((_OFFLINE_TITLES[metric], columns, rows, drows))
    return out


def validity_lines(stats: Statistics) -> list[str]:
    """Whether the offline scores rank methods as rollouts do (runs with both)."""
    out = []
    for v in stats.offline_validity:
        what = _OFFLINE_TITLES[v.metric].split(" (")[0]
        if v.rho is None:
            out.append(f"ρ({what}, rollout success): {v.note}")
        else:
            out.append(
                f"ρ({what}, rollout success) = {v.rho:+.2f} [{_fmt_num(v.lo, True)}, "
                f"{_fmt_num(v.hi, True)}] over {v.pairs} method × task pairs"
            )
    return out


def md_offline(results: RunResults, stats: Statistics) -> list[str]:
    blocks = offline_blocks(results, stats)
    if not blocks:
        return []
    out = [
        "",
        "## Offline evaluation (held-out target demonstrations)",
        "",
        offline_caption(results, stats),
    ]
    if lines := validity_lines(stats):
        out += [
            "",
            "Against rollouts (Spearman, bootstrap over pairs):",
            "",
            *(f"- {line}" for line in lines),
        ]
    for title, columns, rows, drows in blocks:
        out += ["", f"### {title[0].upper()}{title[1:]}", "", _md_table(["Method", *columns], rows)]
        if drows:
            out += ["", _md_table(["Difference", *columns], drows)]
    return out


def html_offline(results: RunResults, stats: Statistics) -> list[str]:
    e = html.escape
    blocks = offline_blocks(results, stats)
    if not blocks:
        return []
    parts = [
        "<h2>Offline evaluation (held-out target demonstrations)</h2>",
        f"<p>{e(offline_caption(results, stats))}</p>",
    ]
    if lines := validity_lines(stats):
        parts.append("<ul>" + "".join(f"<li>{e(line)}</li>" for line in lines) + "</ul>")
    for title, columns, rows, drows in blocks:
        parts += [
            f"<h3>{e(title[0].upper() + title[1:])}</h3>",
            _html_table(["Method", *columns], rows),
        ]
        if drows:
            parts.append(_html_table(["Difference", *columns], drows))
    return parts


def curves_axes(results: RunResults, stats: Statistics) -> Any:  # a matplotlib Figure | None
    """Success against training steps, one panel per task and the average, a line per
    method with its Wilson band."""
    columns = [t for t in (*results.tasks, AVERAGE) if any(c.task == t for c in stats.curve)]
    if not columns or not stats.curve_steps:
        return None
    plt = _pyplot()
    ncols = min(3, len(columns))
    nrows = math.ceil(len(columns) / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.2 * ncols, 3.0 * nrows), squeeze=False)
    for ax in axes.flat[len(columns) :]:
        ax.set_axis_off()
    for ax, task in zip(axes.flat, columns, strict=False):
        for m in results.methods:
            pts = [c for c in (stats.curve_cell(m, task, s) for s in stats.curve_steps) if c]
            if not pts:
                continue
            x = [c.step for c in pts]
            (line,) = ax.plot(x, [c.mean for c in pts], marker="o", ms=3, label=_label(m))
            ax.fill_between(
                x,
                [c.lo for c in pts],
                [c.hi for c in pts],
                color=line.get_color(),
                alpha=0.12,
                linewidth=0,
            )
        ax.set_title(task, fontsize=9)
        ax.set_xlabel("training step", fontsize=8)
        ax.set_ylabel("success (%)", fontsize=8)
        ax.set_ylim(0, 100)
        ax.tick_params(labelsize=7)
    handles, labels = axes.flat[0].get_legend_handles_labels()
    fig.legend(
        handles,
        labels,
        loc="upper center",
        bbox_to_anchor=(0.5, 0.0),
        fontsize=8,
        ncol=min(len(labels), 6),
        frameon=False,
    )
    fig.suptitle(
        "success against training steps (checkpoints of one training; band: Wilson "
        f"{100 * stats.confidence:.0f}%)",
        fontsize=10,
    )
    fig.tight_layout()
    return fig


# --- weights -----------------------------------------------------------------------------


def weights_by_task(
    results: RunResults, method: str = "collage"
) -> tuple[list[str], list[str], np.ndarray]:
    """(tasks, modalities, [tasks, modalities] weights averaged over seeds) of one
    weighted method ("collage", or "collage-fallback" whose candidates include D_target)."""
    mine = [w for w in results.weights if w.method == method]
    tasks = [t for t in results.tasks if any(w.task == t for w in mine)]
    mods: list[str] = []
    for w in mine:
        mods += [m for m in w.weights if m not in mods]
    mat = np.zeros((len(tasks), len(mods)))
    for i, t in enumerate(tasks):
        rows = [w for w in mine if w.task == t]
        for j, m in enumerate(mods):
            mat[i, j] = float(np.mean([w.weights.get(m, 0.0) for w in rows]))
    return tasks, mods, mat


# --- figures -------------------------------------------------------------------------------


def _png(fig: object) -> bytes:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")  # type: ignore[attr-defined]
    plt.close(fig)  # type: ignore[arg-type]
    return buf.getvalue()


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def weights_axes(tasks: list[str], mods: list[str], mat: np.ndarray) -> Any:
    """The weights bar chart (a matplotlib Figure); wide enough that the slanted task
    names (10 pt, 20°) do not run into each other."""
    plt = _pyplot()
    per_task = max(1.2 * max(1, len(mods)) / 2, 0.11 * max(len(t) for t in tasks))
    fig, ax = plt.subplots(figsize=(max(4.0, per_task * len(tasks)), 3.2))
    width = 0.8 / max(1, len(mods))
    x = np.arange(len(tasks))
    for j, m in enumerate(mods):
        ax.bar(x + (j - (len(mods) - 1) / 2) * width, mat[:, j], width, label=m)
    ax.set_xticks(x, tasks, rotation=20, ha="right")
    ax.set_ylabel("weight")
    ax.set_ylim(0, 1)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))  # off the bars
    ax.set_title("COLLAGE modality weights per target task")
    return fig


def weights_figure(tasks: list[str], mods: list[str], mat: np.ndarray) -> bytes:
    return _png(weights_axes(tasks, mods, mat))


def group_small(counts: dict[str, int], fraction: float = OTHERS_FRACTION) -> dict[str, int]:
    """Source tasks under `fraction` of the total folded into "others" (as the paper)."""
    total = sum(counts.values())
    if total == 0:
        return {}
    out: dict[str, int] = {}
    others = 0
    for k, v in sorted(counts.items(), key=lambda kv: (-kv[1], kv[0])):
        if v / total < fraction:
            others += v
        else:
            out[k] = v
    if others:
        out["others"] = others
    return out


def _legend_columns(names: Sequence[str], width_in: float, fontsize: float) -> int:
    """Legend columns that fit `width_in` inches: a column is the longest name + swatch."""
    char_in = 0.62 * fontsize / 72  # a generous average glyph width of the sans font
    col_in = max(len(n) for n in names) * char_in + 0.55
    return max(1, min(len(names), int(width_in // col_in)))


def composition_axes(results: RunResults, task: str) -> Any:  # a matplotlib Figure | None
    """The pies of `task`'s retrieved sets: no text on or beside the slices but their
    percentages; the source tasks are named once, in a legend below all pies (one colour
    per source task across pies), so long task names never run into a neighbour."""
    comps = [c for c in results.compositions if c.task == task and sum(c.counts.values()) > 0]
    if not comps:
        return None
    plt = _pyplot()
    n = len(comps)
    grouped_all = [group_small(dict(c.counts)) for c in comps]
    names = sorted({k for g in grouped_all for k in g if k != "others"})
    legend_names = [*names, *(["others"] if any("others" in g for g in grouped_all) else [])]
    width = max(2.6 * n, 4.0)
    pie_in = min(width / n, 3.2) * 0.8  # each pie's axes: square, with a gap either side
    fig, axes = plt.subplots(1, n, figsize=(width, pie_in + 0.9), squeeze=False)
    fig.subplots_adjust(left=0.02, right=0.98, bottom=0.02, top=pie_in / (pie_in + 0.9))
    cmap = plt.get_cmap("tab20")
    colors = {k: cmap(i % 20) for i, k in enumerate(names)} | {"others": (0.8, 0.8, 0.8, 1.0)}
    for ax, comp, grouped in zip(axes[0], comps, grouped_all, strict=True):
        ax.pie(
            list(grouped.values()),
            colors=[colors[k] for k in grouped],
            autopct=lambda p: f"{p:.0f}%" if p >= 5 else "",  # tiny "others": no text
            pctdistance=0.68,
            startangle=90,
            counterclock=False,
            wedgeprops={"linewidth": 0.8, "edgecolor": "white"},
            textprops={"fontsize": 7},
        )
        total = sum(comp.counts.values())
        ax.set_title(f"{comp.retrieval}\n{total} matches", fontsize=8)
    from matplotlib.patches import Patch

    handles = [Patch(facecolor=colors[k], label=k) for k in legend_names]
    fig.legend(
        handles=handles,
        loc="upper center",
        bbox_to_anchor=(0.5, 0.0),  # below the pies; savefig's tight box takes it in
        ncol=_legend_columns(legend_names, width, 8),
        fontsize=8,
        frameon=False,
        title="source task (under 10%: others)",
        title_fontsize=8,
    )
    fig.suptitle(f"retrieved data by source task: {task}", fontsize=10)
    return fig


def composition_figure(results: RunResults, task: str) -> bytes | None:
    fig = composition_axes(results, task)
    return None if fig is None else _png(fig)


def _strip(frames: np.ndarray) -> np.ndarray:
    return np.concatenate(list(frames), axis=1) if len(frames) else np.zeros((8, 8, 3), np.uint8)


def _match_caption(m: PreviewMatch) -> str:
    return f"{m.retrieval} #{m.rank + 1}: {m.source_task} {m.episode_key}[{m.start}:{m.end}]"


def preview_figures(run_dir: Path, rel: str) -> list[tuple[bytes, str]]:
    """One figure per previewed target segment: its frames, each set's top matches, and a
    line for each set with none (the preview's note: why)."""
    from collage.experiment.results import load_previews

    path = run_dir / rel
    if not path.is_file():
        return []
    plt = _pyplot()
    out = []
    for p in load_previews(path):
        rows: list[tuple[str, np.ndarray | None]] = [
            (f"target {p.episode_key}[{p.start}:{p.end}]", p.target)
        ]
        rows += [(_match_caption(m), f) for m, f in zip(p.matches, p.frames, strict=True)]
        rows += [(f"{name}: no match shown: {note}", None) for name, note in p.notes.items()]
        h, w = p.target.shape[1:3]
        n = max(1, p.target.shape[0])
        heights = [h / w if f is not None else 0.12 for _, f in rows]
        fig, axes = plt.subplots(
            len(rows),
            1,
            figsize=(max(1.1 * n, 6.0), 1.25 * sum(heights) + 0.3 * len(rows)),
            gridspec_kw={"height_ratios": [max(r, 0.12) for r in heights]},
        )
        for ax, (caption, frames) in zip(np.atleast_1d(axes), rows, strict=True):
            ax.set_axis_off()
            if frames is None:  # a note: wrapped text in place of a strip
                ax.text(0, 0.5, caption, fontsize=6, va="center", wrap=True)
                continue
            ax.imshow(_strip(frames))
            ax.set_title(caption, fontsize=7, loc="left")
        where = f"segment {p.segment} ({p.episode_key}[{p.start}:{p.end}])"
        out.append((_png(fig), f"{p.task}: target {where} and its top matches"))
    return out


# --- metadata --------------------------------------------------------------------------------


def stage_rows(results: RunResults) -> list[list[str]]:
    """Per stage: computed in this run (count, wall and CPU seconds) and reused from the
    cache (count, and the seconds they took when they were computed)."""
    agg: dict[str, list[float]] = {}
    for t in results.stage_times:
        a = agg.setdefault(t.stage, [0, 0.0, 0.0, 0, 0.0])
        if t.cached:
            a[3] += 1
            a[4] += t.seconds
        else:
            a[0] += 1
            a[1] += t.seconds
            a[2] += t.cpu_seconds
    return [
        [s, str(int(a[0])), f"{a[1]:.1f}", f"{a[2]:.1f}", str(int(a[3])), f"{a[4]:.1f}"]
        for s, a in agg.items()
    ]


_STAGE_HEADER = [
    "stage",
    "computed",
    "wall s",
    "CPU s (all processes)",
    "reused",
    "wall s when computed",
]


def _fmt_weight(x: float) -> str:
    return f"{x:.2f}" if math.isfinite(x) else "–"


def fmt_rho(w: WeightRank | None, columns: Sequence[str] = ()) -> str:
    """ "+0.80"; names the modalities it is over when they are not all the `columns`."""
    if w is None:
        return "–"
    if w.rho is None:
        return w.note or "undefined"
    over = "" if list(w.modalities) == list(columns) else f" (over {', '.join(w.modalities)})"
    against = "" if w.score == "success" else " (against held-out log-likelihood)"
    return f"{w.rho:+.2f}{over}{against}"


FALLBACK = "collage-fallback"
FALLBACK_CAPTION = (
    "Beyond the paper: the softmax also scores D_target alone (w_target), on held-out "
    "target demonstrations (leave-one-out); a large w_target means no retrieved set "
    "explained the target better than the target's own other demonstrations."
)


def weights_caption(results: RunResults, stats: Statistics) -> str:
    return (
        "ρ: Spearman rank correlation, over the modalities, between COLLAGE's weights and "
        "the success rate (mean over seeds) of the method trained on that modality's "
        "retrieved set alone; ties get average ranks; undefined, not 0, when fewer than 3 "
        "modalities pair up or either side is constant. ρ near +1: the high weights went "
        "to the modalities that work best alone. On a task without their rollouts, ρ is "
        "against their held-out log-likelihood (offline evaluation), and says so."
    )


def _rank(stats: Statistics, task: str) -> WeightRank | None:
    return next((w for w in stats.spearman if w.task == task), None)


# --- rendering ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Figure:
    name: str
    caption: str
    png: bytes


def build_figures(results: RunResults, run_dir: Path) -> list[Figure]:
    figs: list[Figure] = []
    curves = curves_axes(results, statistics_of(results))
    if curves is not None:
        figs.append(Figure(CURVES_PNG, "success against training steps", _png(curves)))
    tasks, mods, mat = weights_by_task(results)
    if tasks:
        figs.append(
            Figure("weights.png", "COLLAGE modality weights", weights_figure(tasks, mods, mat))
        )
    for i, task in enumerate(results.tasks):
        png = composition_figure(results, task)
        if png is not None:
            figs.append(Figure(f"composition-{i}.png", f"retrieved data: {task}", png))
    for i, task in enumerate(results.tasks):
        rel = results.previews.get(task)
        for j, (png, caption) in enumerate(preview_figures(run_dir, rel) if rel else []):
            figs.append(Figure(f"matches-{i}-{j}.png", caption, png))
    return figs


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


POLICIES_CAPTION = (
    "Each final policy is a checkpoint folder (model.safetensors + policy.json) in the run "
    "folder; outputs.json lists, per policy, the data and weights it came from and its "
    "scores. Serve one with `collage serve RUN_DIR --task T --method M --seed S`, export its "
    "training mixture with `collage export RUN_DIR --task T --method M ...` "
    "(docs/deploy.md)."
)


def policy_rows(results: RunResults) -> list[list[str]]:
    return [
        [
            p.task,
            _label(p.method),
            str(p.seed),
            p.checkpoint,
            "hard links into the cache" if p.link == "hardlink" else "copied from the cache",
        ]
        for p in results.policies
    ]


_POLICY_HEADER = ["Task", "Method", "Seed", "Checkpoint (in the run folder)", "Files"]


def render_markdown(results: RunResults, figures: Sequence[Figure]) -> str:
    stats = statistics_of(results)
    table = success_table(results, stats)
    out = [f"# COLLAGE run `{results.name}`", ""]
    out += [f"Started {results.started}, finished {results.finished or '(unfinished)'}.", ""]
    out += ["## Success rate (%)", ""]
    if table.rows:
        out += [
            success_caption(results, stats),
            "",
            _md_table(
                ["Method", *table.columns], _success_rows(results, stats, table, markdown=True)
            ),
        ]
        out += [
            *(
                ["", *(f"- {n}" for n in _stats_notes(results, stats))]
                if _stats_notes(results, stats)
                else []
            )
        ]
    else:
        out += ["No evaluations in this run."]
    out += md_decision(results, stats)
    out += md_differences(results, stats)
    out += md_curves(results, stats, figures)
    out += md_offline(results, stats)
    tasks, mods, mat = weights_by_task(results)
    out += ["", "## Modality weights (COLLAGE)", ""]
    if tasks:
        rows = [
            [t, *(_fmt_weight(x) for x in mat[i]), fmt_rho(_rank(stats, t), mods)]
            for i, t in enumerate(tasks)
        ]
        out += [weights_caption(results, stats), ""]
        out += [_md_table(["Task", *(f"w_{m}" for m in mods), "ρ (weights, success)"], rows)]
    else:
        out += ["No COLLAGE weights in this run."]
    if results.weights:
        header, rows = weights_explained_rows(results)
        out += [
            "",
            "### Why the weights are what they are",
            "",
            WEIGHTS_EXPLAINED_CAPTION,
            "",
            _md_table(header, rows),
        ]
        out += [
            *(
                ["", *(f"- Warning: {w}" for w in weight_warnings(results))]
                if weight_warnings(results)
                else []
            )
        ]
    tasks, mods, mat = weights_by_task(results, FALLBACK)
    if tasks:
        out += ["", f"## Weights with the candidate D_target ({_label(FALLBACK)})", ""]
        out += [FALLBACK_CAPTION, ""]
        out += [
            _md_table(
                ["Task", *(f"w_{m}" for m in mods)],
                [[t, *(_fmt_weight(x) for x in mat[i])] for i, t in enumerate(tasks)],
            )
        ]
    out += ["", "## Retrieved data by source task", ""]
    comp_rows = [
        [c.task, c.retrieval, str(sum(c.counts.values())), str(c.frames), _top_sources(c.counts)]
        for c in results.compositions
    ]
    if comp_rows:
        header = ["Target", "Retrieved set", "matches", "frames", "largest sources"]
        out += [_md_table(header, comp_rows)]
        out += [
            *(["", *(f"- {n}" for n in fallback_notes(results))] if fallback_notes(results) else [])
        ]
    else:
        out += ["No retrieval in this run."]
    out += md_datasets(results)
    out += md_precision(results, statistics_of(results))
    if results.policies:
        out += [
            "",
            "## Policies",
            "",
            POLICIES_CAPTION,
            "",
            _md_table(_POLICY_HEADER, policy_rows(results)),
        ]
    out += ["", "## Figures", ""]
    for f in figures:
        alt = f.caption.replace("[", "(").replace("]", ")")
        out += [f"![{alt}]({f.name})", "", f"*{f.caption}*", ""]
    out += ["## Run metadata", "", "### Time per stage", ""]
    out += [_md_table(_STAGE_HEADER, stage_rows(results)), ""]
    out += ["### Package versions", ""]
    out += [_md_table(["package", "version"], [[k, v] for k, v in results.versions.items()])]
    if results.notes:
        out += ["", "### Notes", "", *(f"- {n}" for n in results.notes)]
    out += ["", "### Configuration", "", "```toml", results.config_text.rstrip(), "```", ""]
    return "\n".join(out)


def fallback_notes(results: RunResults) -> list[str]:
    """The fallbacks each retrieved set's retrieval took, as "target / set: note" lines
    (shown under the table of retrieved data)."""
    return [f"{c.task} / {c.retrieval}: {n}" for c in results.compositions for n in c.notes]


def _top_sources(counts: dict[str, int] | object, n: int = 3) -> str:
    items = sorted(dict(counts).items(), key=lambda kv: (-kv[1], kv[0]))  # type: ignore[call-overload]
    total = sum(v for _, v in items) or 1
    return ", ".join(f"{k} {100 * v / total:.0f}%" for k, v in items[:n])


_CSS = """
body{font-family:system-ui,sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;margin:1em 0;font-size:14px}
th,td{border:1px solid #ccc;padding:4px 8px;text-align:right}
th:first-child,td:first-child{text-align:left}
th{background:#f3f3f3} figure{margin:1.5em 0} img{max-width:100%}
figcaption{font-size:13px;color:#555} pre{background:#f7f7f7;padding:1em;overflow:auto}
"""


def html_weights(results: RunResults, stats: Statistics) -> list[str]:
    """The weights sections: COLLAGE's per task with ρ, the scores behind them and their
    warnings, and COLLAGE+T's."""
    e = html.escape
    parts: list[str] = []
    tasks, mods, mat = weights_by_task(results)
    parts.append("<h2>Modality weights (COLLAGE)</h2>")
    if tasks:
        parts.append(f"<p>{e(weights_caption(results, stats))}</p>")
        rows = [
            [e(t), *(_fmt_weight(x) for x in mat[i]), e(fmt_rho(_rank(stats, t), mods))]
            for i, t in enumerate(tasks)
        ]
        header = ["Task", *(f"w<sub>{e(m)}</sub>" for m in mods), "ρ (weights, success)"]
        parts.append(_html_table(header, rows))
    else:
        parts.append("<p>No COLLAGE weights in this run.</p>")
    if results.weights:
        header, rows = weights_explained_rows(results)
        parts += [
            "<h3>Why the weights are what they are</h3>",
            f"<p>{e(WEIGHTS_EXPLAINED_CAPTION)}</p>",
            _html_table([e(h) for h in header], [[e(c) for c in r] for r in rows]),
        ]
        if warnings := weight_warnings(results):
            parts.append("<ul>" + "".join(f"<li>Warning: {e(w)}</li>" for w in warnings) + "</ul>")
    tasks, mods, mat = weights_by_task(results, FALLBACK)
    if tasks:
        parts.append(f"<h2>Weights with the candidate D_target ({e(_label(FALLBACK))})</h2>")
        parts.append(f"<p>{e(FALLBACK_CAPTION)}</p>")
        parts.append(
            _html_table(
                ["Task", *(f"w<sub>{e(m)}</sub>" for m in mods)],
                [[e(t), *(_fmt_weight(x) for x in mat[i])] for i, t in enumerate(tasks)],
            )
        )
    return parts


def html_compositions(results: RunResults) -> list[str]:
    """Retrieved data by source task, with the fallbacks retrieval took."""
    e = html.escape
    parts: list[str] = []
    parts.append("<h2>Retrieved data by source task</h2>")
    comp_rows = [
        [
            e(c.task),
            e(c.retrieval),
            str(sum(c.counts.values())),
            str(c.frames),
            e(_top_sources(c.counts)),
        ]
        for c in results.compositions
    ]
    if comp_rows:
        header = ["Target", "Retrieved set", "matches", "frames", "largest sources"]
        parts.append(_html_table(header, comp_rows))
        if fallback_notes(results):
            parts.append(
                "<ul class='notes'>"
                + "".join(f"<li>{e(n)}</li>" for n in fallback_notes(results))
                + "</ul>"
            )
    return parts


def render_html(results: RunResults, figures: Sequence[Figure]) -> str:
    e = html.escape
    stats = statistics_of(results)
    table = success_table(results, stats)
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'>",
        f"<title>COLLAGE run {e(results.name)}</title><style>{_CSS}</style></head><body>",
        f"<h1>COLLAGE run <code>{e(results.name)}</code></h1>",
        f"<p>Started {e(results.started)}, finished {e(results.finished or '(unfinished)')}.</p>",
        "<h2>Success rate (%)</h2>",
    ]
    if table.rows:
        parts.append(f"<p>{e(success_caption(results, stats))}</p>")
        header = ["Method", *(e(c) for c in table.columns)]
        parts.append(_html_table(header, _success_rows(results, stats, table, markdown=False)))
        notes = _stats_notes(results, stats)
        if notes:
            parts.append("<ul>" + "".join(f"<li>{e(n)}</li>" for n in notes) + "</ul>")
    else:
        parts.append("<p>No evaluations in this run.</p>")
    parts += html_decision(results, stats)
    parts += html_differences(results, stats)
    parts += html_curves(results, stats)
    parts += html_offline(results, stats)
    parts += html_weights(results, stats)
    parts += html_compositions(results)
    parts += html_datasets(results)
    parts += html_precision(results, statistics_of(results))
    if results.policies:
        parts.append(f"<h2>Policies</h2><p>{e(POLICIES_CAPTION)}</p>")
        parts.append(_html_table(_POLICY_HEADER, [[e(c) for c in r] for r in policy_rows(results)]))
    parts.append("<h2>Figures</h2>")
    for f in figures:
        b64 = base64.b64encode(f.png).decode("ascii")
        parts.append(
            f"<figure><img alt='{e(f.caption)}' src='data:image/png;base64,{b64}'>"
            f"<figcaption>{e(f.caption)}</figcaption></figure>"
        )
    parts.append("<h2>Run metadata</h2><h3>Time per stage</h3>")
    parts.append(_html_table(_STAGE_HEADER, [[e(c) for c in r] for r in stage_rows(results)]))
    parts.append("<h3>Package versions</h3>")
    parts.append(
        _html_table(["package", "version"], [[e(k), e(v)] for k, v in results.versions.items()])
    )
    if results.notes:
        parts.append("<h3>Notes</h3><ul>" + "".join(f"<li>{e(n)}</li>" for n in results.notes))
        parts.append("</ul>")
    parts.append(f"<h3>Configuration</h3><pre>{e(results.config_text)}</pre>")
    parts.append("</body></html>")
    return "\n".join(parts)


def write_report(run_dir: str | Path) -> tuple[Path, Path]:
    """Render `run_dir/report/report.md` and `report.html`; returns both paths."""
    run_dir = Path(run_dir)
    results = RunResults.load(run_dir)
    figures = build_figures(results, run_dir)
    dst = run_dir / REPORT_DIR
    with atomic_dir(dst, overwrite=True) as tmp:
        for f in figures:
            (tmp / f.name).write_bytes(f.png)
        (tmp / "report.md").write_text(render_markdown(results, figures), encoding="utf-8")
        (tmp / "report.html").write_text(render_html(results, figures), encoding="utf-8")
    return dst / "report.md", dst / "report.html"


def format_table_text(results: RunResults) -> str:
    """The success table as plain text, for the terminal: n, mean ± std and intervals."""
    stats = statistics_of(results)
    table = success_table(results, stats)
    if not table.rows:
        return "(no evaluations)"
    header = ["Method", *table.columns]
    rows = [
        [
            label,
            *(
                fmt_cell(cell) + (_odd_n(results, stats, cell) if cell is not None else "")
                for cell in table.cells[i]
            ),
        ]
        for i, label in enumerate(table.labels)
    ]
    for c in range(len(table.columns)):
        for i in table.best[c]:
            rows[i][c + 1] += " *"
    widths = [max(len(str(r[j])) for r in [header, *rows]) for j in range(len(header))]
    lines = ["  ".join(str(v).ljust(w) for v, w in zip(header, widths, strict=True))]
    lines += ["  ".join(str(v).ljust(w) for v, w in zip(r, widths, strict=True)) for r in rows]
    pct = f"{100 * stats.confidence:.0f}%"
    return "\n".join(lines) + (
        f"\n(n = {n_text(results, stats)} per cell; success rate %, mean ± std over seeds "
        f"(population) [{pct} Wilson interval over the pooled rollouts]; * = best in column)"
    )


def format_curve_text(results: RunResults) -> str:
    """The average over tasks against training steps (`[eval].at_steps`), for the
    terminal; "" for a run without snapshots."""
    stats = statistics_of(results)
    if not stats.curve_steps:
        return ""
    header = ["Method", *(f"step {s:,}" for s in stats.curve_steps)]
    rows = [
        [_label(m), *(fmt_cell(stats.curve_cell(m, AVERAGE, s)) for s in stats.curve_steps)]
        for m in results.methods
        if any(stats.curve_cell(m, AVERAGE, s) for s in stats.curve_steps)
    ]
    return _text_table(header, rows)


def format_reading_text(results: RunResults) -> list[str]:
    """What the final table supports, one line per method against BC on the average:
    the paired difference, its interval (seeds+episodes where there are several seeds,
    else the rollouts'), whether it separates the two, and a method below BC said so."""
    stats = statistics_of(results)
    if "bc" not in results.methods:
        return []
    seeds, per = sample_size(results, stats)
    several = len(seeds) > 1
    pct = f"{100 * stats.confidence:.0f}%"
    kind = (
        "training seeds and rollouts"
        if several
        else f"rollouts only: one training seed, {per or 'varying'} rollouts per cell"
    )
    lines = [f"Against BC on the average (percentage points, paired, {pct} interval over {kind}):"]
    for m in results.methods:
        d = stats.difference(m, AVERAGE, reference="bc")
        if m == "bc" or d is None or d.mean is None:
            continue
        lo, hi = (d.seeds_lo, d.seeds_hi) if several else (d.lo, d.hi)
        sep = d.seeds_excludes_zero if several else d.excludes_zero
        if lo is None or hi is None:
            continue
        where = "above" if d.mean > 0 else "below" if d.mean < 0 else "level with"
        verdict = (
            f"{where} BC, separated"
            if sep
            else f"{where} BC, not separated from it (the interval holds 0)"
        )
        lines.append(f"  {_label(m):<10} {d.mean:+.1f} [{lo:+.1f}, {hi:+.1f}]  {verdict}")
    return lines if len(lines) > 1 else []


# --- which method to deploy ----------------------------------------------------------------

SCORE_NAMES = {
    "success": "rollout success (%)",
    "log_likelihood": "held-out log-likelihood (offline evaluation, no rollouts; higher is better)",
}


def _score_name(score: str) -> str:
    return SCORE_NAMES.get(score, score)


def _fmt_score(score: str, x: float | None, signed: bool = False) -> str:
    if x is None:
        return "–"
    if score == "success":
        return f"{x:+.1f}" if signed else f"{x:.1f}"
    return _fmt_num(x, signed)


def policy_for(results: RunResults, task: str, method: str) -> PolicyRef | None:
    """The policy to deploy of `method` on `task`: of its seeds, the one with the best
    own score (rollout success, else mean held-out log-likelihood); the first on a tie."""
    mine = [p for p in results.policies if p.task == task and p.method == method]
    if not mine:
        return None

    def own(p: PolicyRef) -> float:
        rates = [
            r.success_rate
            for r in results.evaluations
            if (r.task, r.method, r.seed) == (task, method, p.seed)
        ]
        lls = [
            r.log_likelihood
            for r in results.offline
            if (r.task, r.method, r.seed) == (task, method, p.seed)
        ]
        return float(np.mean(rates)) if rates else float(np.mean(lls)) if lls else 0.0

    return max(mine, key=own)  # max keeps the first of equals


def _names(methods: Sequence[str]) -> str:
    labels = [_label(m) for m in methods]
    return labels[0] if len(labels) == 1 else f"{', '.join(labels[:-1])} and {labels[-1]}"


def decision_caption(stats: Statistics) -> str:
    r = stats.rankings[0]
    pct = f"{100 * stats.confidence:.0f}%"
    return (
        f"Ranked by {_score_name(r.score)}, best first. A method is within the best's "
        f"interval when the {pct} {r.interval} bootstrap interval of the paired "
        "difference best − method holds 0 (or the two cannot be paired): the run does "
        "not separate it from the best."
    )


def _shown_rankings(stats: Statistics) -> list[Ranking]:
    """The rankings to show: the average only over several tasks (of one, it repeats it)."""
    several = sum(r.task != AVERAGE for r in stats.rankings) > 1
    return [r for r in stats.rankings if several or r.task != AVERAGE]


def decision_lines(results: RunResults, stats: Statistics) -> list[str]:
    """Per task: the method to deploy, its policy and the methods not separated from it;
    on the average: the best and those. Empty for a run with neither rollouts nor
    offline scores."""
    out = []
    for r in _shown_rankings(stats):
        if len(r.methods) > 1:
            rest = (
                f"{_names(r.within)} {'is' if len(r.within) == 1 else 'are'} within its interval"
                if r.within
                else "every other method is below it (separated)"
            )
        else:
            rest = "the only method with a score"
        if r.task == AVERAGE:
            out.append(f"{AVERAGE} over the targets: {_label(r.best)} best; {rest}")
            continue
        p = policy_for(results, r.task, r.best)
        where = f" ({p.checkpoint})" if p is not None else " (no final policy in this run)"
        out.append(f"{r.task}: deploy {_label(r.best)}{where}; {rest}")
    return out


_RANK_HEADER = ["Task", "Rank", "Method", "Score [interval]", "Best − method [interval]", "Verdict"]


def ranking_rows(stats: Statistics) -> list[list[str]]:
    """One row per task (and AVERAGE) × method, best first (plain text: escape for HTML)."""
    several = bool(stats.rankings) and stats.rankings[0].interval.startswith("seeds")
    rows = []
    for r in _shown_rankings(stats):
        for i, m in enumerate(r.methods):
            s = r.score
            cell = (
                f"{_fmt_score(s, r.means[i])} [{_fmt_score(s, r.los[i])}, "
                f"{_fmt_score(s, r.his[i])}]"
            )
            d = stats.ranking_difference(m, r.task)
            if i == 0:
                diff, verdict = "", "best"
            elif d is None or d.mean is None:
                diff, verdict = "–", f"within (not paired: {d.note if d else 'no record'})"
            else:
                lo, hi = (d.seeds_lo, d.seeds_hi) if several else (d.lo, d.hi)
                diff = (
                    f"{_fmt_score(s, d.mean, True)} [{_fmt_score(s, lo, True)}, "
                    f"{_fmt_score(s, hi, True)}]"
                )
                verdict = "within (holds 0)" if m in r.within else "below (separated)"
            rows.append([r.task if i == 0 else "", str(i + 1), _label(m), cell, diff, verdict])
    return rows


def md_decision(results: RunResults, stats: Statistics) -> list[str]:
    if not stats.rankings:
        return []
    return [
        "",
        "## Which method to deploy",
        "",
        decision_caption(stats),
        "",
        *(f"- {line}" for line in decision_lines(results, stats)),
        "",
        _md_table(_RANK_HEADER, ranking_rows(stats)),
    ]


def html_decision(results: RunResults, stats: Statistics) -> list[str]:
    e = html.escape
    if not stats.rankings:
        return []
    return [
        "<h2>Which method to deploy</h2>",
        f"<p>{e(decision_caption(stats))}</p>",
        "<ul>" + "".join(f"<li>{e(x)}</li>" for x in decision_lines(results, stats)) + "</ul>",
        _html_table(_RANK_HEADER, [[e(c) for c in r] for r in ranking_rows(stats)]),
    ]


# --- why the weights are what they are ----------------------------------------------------

ONE_HOT = 0.99  # the largest weight above this: the softmax picked one set
UNIFORM = 0.02  # every weight within this of each other: the softmax picked none


@dataclass(frozen=True)
class WeightReading:
    """One weighted method's weights on one task against their scores S_f and T."""

    weights: TaskWeights
    spread: float | None  # (max S − min S) / T; None without scores or T
    warning: str  # "" when the weights are neither one-hot nor uniform


def read_weights(w: TaskWeights) -> WeightReading:
    """The spread of the scores against T and, for one-hot or uniform weights, a warning
    naming the T at which the largest weight would be `SPREAD_LARGEST` (weighting)."""
    mods = [m for m in w.weights if m in w.scores]
    scores = [float(w.scores[m]) for m in mods]
    t = w.temperature
    spread = (max(scores) - min(scores)) / t if scores and t > 0 else None
    ws = [float(x) for x in w.weights.values()]
    if len(ws) < 2:
        return WeightReading(w, spread, "")
    if max(ws) > ONE_HOT:
        kind = f"one-hot (w_{max(w.weights, key=lambda m: w.weights[m])} = {max(ws):.3f})"
    elif max(ws) - min(ws) <= UNIFORM:
        kind = f"uniform (every weight within {UNIFORM} of the others)"
    else:
        return WeightReading(w, spread, "")
    if len(scores) < len(ws) or t <= 0:
        return WeightReading(w, spread, f"weights {kind}; no scores recorded to suggest a T")
    suggested = temperature_for(scores)
    at = f"the scores' spread/T = {spread:.3g} at T = {t:g}" if spread is not None else ""
    if suggested is None:
        return WeightReading(
            w,
            spread,
            f"weights {kind}: {at}; the best scores are tied, so no temperature spreads them",
        )
    return WeightReading(
        w,
        spread,
        (
            f"weights {kind}: {at}; T ≈ {suggested:.3g} would make the largest weight "
            f"{SPREAD_LARGEST} ([weighting].temperature; spread/T = 1 at T = "
            f"{spread * t:.3g})"
        ),
    )


def _score_unit(w: TaskWeights) -> str:
    """What S is: "log-likelihood summed over 4 action dims, mean over target pairs"."""
    dims = (
        f"summed over {w.action_dim} action dim{'' if w.action_dim == 1 else 's'}"
        if w.action_dim
        else "summed over the action dims"
    )
    pairs = {"mean": ", mean over target pairs", "sum": ", summed over target pairs"}
    return f"log-likelihood {dims}{pairs.get(w.reduction, '')}"


WEIGHTS_EXPLAINED_CAPTION = (
    "Each set's reference score S_f (its reference policy's log-likelihood of the target's "
    "actions, in raw action units: summed over the action dimensions, so it grows with "
    "them) beside its weight w_f = softmax(S / T). Spread/T = (max S − min S) / T: near 0 "
    f"the weights are uniform, above ~5 one-hot. Warned: one-hot (largest > {ONE_HOT}) or "
    f"uniform (all within {UNIFORM}); the suggested T is the one at which the largest "
    f"weight would be {SPREAD_LARGEST} (one set ahead, the others still drawn)."
)


def weights_explained_rows(results: RunResults) -> tuple[list[str], list[list[str]]]:
    """(header, rows): per weighted method × task × seed, "w (S)" per set, the spread, T,
    what S is, the warning (plain text)."""
    mods: list[str] = []
    for w in results.weights:
        mods += [m for m in w.weights if m not in mods]
    header = ["Task", "Method", *(f"w ({m}: S)" for m in mods), "spread/T", "T", "S", "warning"]
    rows = []
    for w in results.weights:
        r = read_weights(w)
        cells = [
            (
                f"{_fmt_weight(float(w.weights[m]))} ({_fmt_num(float(w.scores[m]))})"
                if m in w.scores
                else _fmt_weight(float(w.weights[m]))
            )
            if m in w.weights
            else "–"
            for m in mods
        ]
        rows.append(
            [
                w.task,
                _label(w.method),
                *cells,
                _fmt_num(r.spread),
                f"{w.temperature:g}" if w.temperature else "–",
                _score_unit(w),
                r.warning or "–",
            ]
        )
    return header, rows


def weight_warnings(results: RunResults) -> list[str]:
    return [
        f"{w.task} / {_label(w.method)}: {r.warning}"
        for w in results.weights
        if (r := read_weights(w)).warning
    ]


# --- where the retrieved data came from ------------------------------------------------------


def _robot(c: Composition, dataset: str) -> str:
    """A dataset's embodiment, else its name (the report says which)."""
    return c.embodiments.get(dataset) or dataset


def dataset_rows(results: RunResults) -> list[list[str]]:
    """Per retrieved set: every source dataset with its embodiment and share (none folded
    into "others": a small share of another robot's data is what to see), and the shares
    per embodiment."""
    rows = []
    for c in results.compositions:
        total = sum(c.by_dataset.values())
        if not total:
            continue
        items = sorted(c.by_dataset.items(), key=lambda kv: (-kv[1], kv[0]))
        by_robot: Counter[str] = Counter()
        for k, v in items:
            by_robot[_robot(c, k)] += v
        rows.append(
            [
                c.task,
                c.retrieval,
                c.target_embodiment or "–",
                ", ".join(
                    f"{k} ({c.embodiments.get(k) or 'embodiment unknown'}) {100 * v / total:.0f}%"
                    for k, v in items
                ),
                ", ".join(f"{k} {100 * v / total:.0f}%" for k, v in by_robot.most_common()),
            ]
        )
    return rows


_DATASET_HEADER = ["Target", "Retrieved set", "target's embodiment", "by dataset", "by embodiment"]


def embodiment_warnings(results: RunResults) -> list[str]:
    """A set drawing from a dataset whose embodiment (from its metadata) is not the
    target's, with its share; silent where either embodiment is unknown."""
    out = []
    for c in results.compositions:
        total = sum(c.by_dataset.values())
        mine = c.target_embodiment.casefold()
        for k, v in sorted(c.by_dataset.items(), key=lambda kv: (-kv[1], kv[0])):
            other = c.embodiments.get(k, "")
            if total and mine and other and other.casefold() != mine:
                out.append(
                    f"{c.task} / {c.retrieval}: {100 * v / total:.0f}% of its matches "
                    f"come from {k} ({other}), another embodiment than the target's "
                    f"({c.target_embodiment})"
                )
    return out


def md_datasets(results: RunResults) -> list[str]:
    rows = dataset_rows(results)
    if not rows:
        return []
    return [
        "",
        "## Retrieved data by dataset and embodiment",
        "",
        'Every source dataset of each set (none folded into "others"); embodiment: '
        "LeRobot's robot_type, robomimic's robots, an RLDS dataset's builder name.",
        "",
        _md_table(_DATASET_HEADER, rows),
        *(
            ["", *(f"- Warning: {w}" for w in embodiment_warnings(results))]
            if embodiment_warnings(results)
            else []
        ),
    ]


def html_datasets(results: RunResults) -> list[str]:
    e = html.escape
    rows = dataset_rows(results)
    if not rows:
        return []
    parts = [
        "<h2>Retrieved data by dataset and embodiment</h2>",
        _html_table(_DATASET_HEADER, [[e(c) for c in r] for r in rows]),
    ]
    if warnings := embodiment_warnings(results):
        parts.append("<ul>" + "".join(f"<li>Warning: {e(w)}</li>" for w in warnings) + "</ul>")
    return parts


# --- the terminal summary ----------------------------------------------------------------------


def _text_table(header: Sequence[str], rows: Sequence[Sequence[str]], indent: str = "") -> str:
    widths = [max(len(str(r[j])) for r in [header, *rows]) for j in range(len(header))]
    return "\n".join(
        indent + "  ".join(str(v).ljust(w) for v, w in zip(r, widths, strict=True)).rstrip()
        for r in (header, *rows)
    )


def format_offline_text(results: RunResults) -> str:
    """The held-out log-likelihood table (and its differences to BC), for the terminal."""
    stats = statistics_of(results)
    blocks = [
        b for b in offline_blocks(results, stats) if b[0] == _OFFLINE_TITLES["log_likelihood"]
    ]
    if not blocks:
        return ""
    title, columns, rows, drows = blocks[0]
    text = f"{title[0].upper()}{title[1:]} — mean [interval over seeds, then folds]:\n"
    text += _text_table(["Method", *columns], rows)
    if drows:
        text += "\n" + _text_table(["Difference", *columns], drows)
    return text


def format_decision_text(results: RunResults) -> list[str]:
    """Which method to deploy and the ranking behind it, for the terminal."""
    stats = statistics_of(results)
    if not stats.rankings:
        return []
    return [
        "Which method to deploy. " + decision_caption(stats),
        *(f"  {line}" for line in decision_lines(results, stats)),
        _text_table(_RANK_HEADER, ranking_rows(stats), indent="  "),
    ]


def format_weights_text(results: RunResults) -> list[str]:
    """One line per weighted method × task: the weights with their scores, and the
    warnings of one-hot or uniform weights."""
    out = []
    for w in results.weights:
        r = read_weights(w)
        sets = ", ".join(
            f"{m} {_fmt_weight(float(x))}"
            + (f" (S {_fmt_num(float(w.scores[m]))})" if m in w.scores else "")
            for m, x in w.weights.items()
        )
        extra = (
            f"; T = {w.temperature:g}, spread/T = {_fmt_num(r.spread)}"
            if r.spread is not None
            else ""
        )
        out.append(f"  {w.task} / {_label(w.method)}: {sets}{extra}")
        if r.warning:
            out.append(f"    warning: {r.warning}")
    if out:
        unit = _score_unit(results.weights[0])
        out.insert(0, f"Modality weights w = softmax(S / T), S: the reference policy's {unit}:")
    return out


def format_sources_text(results: RunResults) -> list[str]:
    """The retrieved sets' datasets, where a prior has several or an embodiment differs."""
    rows = dataset_rows(results)
    several = any(len(c.by_dataset) > 1 for c in results.compositions)
    out = [f"  {r[0]} / {r[1]}: {r[3]}" for r in rows] if several else []
    out += [f"  warning: {w}" for w in embodiment_warnings(results)]
    return ["Retrieved data by dataset:", *out] if out else []
