"""Offline evaluation on held-out target demonstrations: scores and − BC differences per
metric, and whether they rank methods as rollouts do."""

from __future__ import annotations

from collage.experiment.report.format import _fmt_num, _label, _seeds_text
from collage.experiment.report.tables import Table, table
from collage.experiment.results import (
    RunResults,
)
from collage.experiment.stats import (
    AVERAGE,
    OFFLINE_METRICS,
    Statistics,
)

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


def offline_tables(results: RunResults, stats: Statistics) -> list[tuple[Table, Table]]:
    """Per metric: its table of scores (titled by the metric) and its − BC differences."""
    return [
        (
            table(["Method", *columns], rows, title=f"{title[0].upper()}{title[1:]}"),
            table(["Difference", *columns], drows),
        )
        for title, columns, rows, drows in offline_blocks(results, stats)
    ]
