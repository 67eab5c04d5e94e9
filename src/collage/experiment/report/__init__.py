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

The package, one module per idea: `format` (numbers, intervals, names), one module per
part of the report (`success`, `decision`, `curves`, `offline`, `weights`, `retrieved`,
`metadata`: each builds its tables and captions), `figures` (the PNGs), the two
renderers of the page (`markdown`, `html`) and the terminal summary (`text`).
"""

from __future__ import annotations

from pathlib import Path

from collage.atomic import atomic_dir
from collage.experiment.report.decision import decision_lines, ranking_rows
from collage.experiment.report.figures import (
    CURVES_PNG,
    build_figures,
    composition_axes,
    weights_axes,
)
from collage.experiment.report.format import fmt_cell, fmt_difference, statistics_of
from collage.experiment.report.html import render_html
from collage.experiment.report.markdown import render_markdown
from collage.experiment.report.retrieved import (
    dataset_rows,
    embodiment_warnings,
    fallback_notes,
    group_small,
)
from collage.experiment.report.success import success_table
from collage.experiment.report.text import (
    format_curve_text,
    format_decision_text,
    format_offline_text,
    format_reading_text,
    format_sources_text,
    format_table_text,
    format_weights_text,
)
from collage.experiment.report.weights import (
    read_weights,
    weights_by_task,
    weights_explained_rows,
)
from collage.experiment.results import RunResults

__all__ = [
    "CURVES_PNG",
    "REPORT_DIR",
    "composition_axes",
    "dataset_rows",
    "decision_lines",
    "embodiment_warnings",
    "fallback_notes",
    "fmt_cell",
    "fmt_difference",
    "format_curve_text",
    "format_decision_text",
    "format_offline_text",
    "format_reading_text",
    "format_sources_text",
    "format_table_text",
    "format_weights_text",
    "group_small",
    "ranking_rows",
    "read_weights",
    "render_html",
    "render_markdown",
    "statistics_of",
    "success_table",
    "weights_axes",
    "weights_by_task",
    "weights_explained_rows",
    "write_report",
]

REPORT_DIR = "report"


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
