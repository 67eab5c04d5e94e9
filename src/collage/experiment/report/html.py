"""The report as one self-contained HTML page (figures embedded as base64 PNGs): the
sections' `Table`s drawn as HTML tables, every text escaped, bold as `<b>`, a subscript
as `<sub>`."""

from __future__ import annotations

import base64
import html
from collections.abc import Sequence

from collage.experiment.report.curves import curve_caption, curve_tables
from collage.experiment.report.decision import decision_caption, decision_lines, ranking_table
from collage.experiment.report.figures import Figure
from collage.experiment.report.format import statistics_of
from collage.experiment.report.hindsight import hindsight_tables
from collage.experiment.report.metadata import policy_table, stage_table, versions_table
from collage.experiment.report.offline import offline_caption, offline_tables, validity_lines
from collage.experiment.report.retrieved import (
    composition_table,
    dataset_table,
    precision_rho_table,
    precision_table,
)
from collage.experiment.report.success import difference_tables, success_section
from collage.experiment.report.tables import Cell, Table
from collage.experiment.report.weights import (
    fallback_table,
    weights_explained_table,
    weights_table,
)
from collage.experiment.results import RunResults
from collage.experiment.stats import Statistics

e = html.escape

_CSS = """
body{font-family:system-ui,sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;margin:1em 0;font-size:14px}
th,td{border:1px solid #ccc;padding:4px 8px;text-align:right}
th:first-child,td:first-child{text-align:left}
th{background:#f3f3f3} figure{margin:1.5em 0} img{max-width:100%}
figcaption{font-size:13px;color:#555} pre{background:#f7f7f7;padding:1em;overflow:auto}
"""

PRECISION_RHO_CAPTION = (
    "Spearman ρ between COLLAGE's weights and the precision of each modality's set."
)


def cell(c: Cell) -> str:
    text = e(c.text) + (f"<sub>{e(c.sub)}</sub>" if c.sub else "")
    return f"<b>{text}</b>" if c.bold else text


def table(t: Table) -> str:
    head = "".join(f"<th>{cell(c)}</th>" for c in t.columns)
    body = "".join("<tr>" + "".join(f"<td>{cell(c)}</td>" for c in r) + "</tr>" for r in t.rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def bullets(items: Sequence[str], attrs: str = "") -> str:
    return f"<ul{attrs}>" + "".join(f"<li>{e(x)}</li>" for x in items) + "</ul>"


def block(t: Table, level: int = 2) -> list[str]:
    """The table's heading (if titled), caption, the table and its notes, one part each."""
    parts = [f"<h{level}>{e(t.title)}</h{level}>"] if t.title else []
    parts += [f"<p>{e(t.caption)}</p>"] if t.caption else []
    parts.append(table(t))
    return parts + ([bullets(t.notes)] if t.notes else [])


def decision(results: RunResults, stats: Statistics) -> list[str]:
    if not stats.rankings:
        return []
    return [
        "<h2>Which method to deploy</h2>",
        f"<p>{e(decision_caption(stats))}</p>",
        bullets(decision_lines(results, stats)),
        table(ranking_table(stats)),
    ]


def curves(results: RunResults, stats: Statistics) -> list[str]:
    tables = curve_tables(results, stats)
    if not tables:
        return []
    parts = ["<h2>Learning curves</h2>", f"<p>{e(curve_caption(results, stats))}</p>"]
    for success, diff in tables:
        parts += block(success, 3) + (block(diff) if diff else [])
    return parts


def hindsight(results: RunResults, stats: Statistics) -> list[str]:
    return [part for t in hindsight_tables(results, stats) for part in block(t)]


def offline(results: RunResults, stats: Statistics) -> list[str]:
    tables = offline_tables(results, stats)
    if not tables:
        return []
    parts = [
        "<h2>Offline evaluation (held-out target demonstrations)</h2>",
        f"<p>{e(offline_caption(results, stats))}</p>",
    ]
    if lines := validity_lines(stats):
        parts.append(bullets(lines))
    for scores, diff in tables:
        parts += block(scores, 3) + ([table(diff)] if diff else [])
    return parts


def weights(results: RunResults, stats: Statistics) -> list[str]:
    """COLLAGE's weights with ρ, the scores behind them and their warnings, COLLAGE+T's."""
    t = weights_table(results, stats)
    parts = block(t) if t else [f"<h2>{e(t.title)}</h2>", "<p>No COLLAGE weights in this run.</p>"]
    if results.weights:
        parts += block(weights_explained_table(results), 3)
    if fallback := fallback_table(results):
        parts += block(fallback)
    return parts


def retrieved(results: RunResults, stats: Statistics) -> list[str]:
    """By source task (the fallbacks retrieval took below), by dataset and embodiment
    (no caption here), and the sets' precision."""
    t = composition_table(results)
    parts = [f"<h2>{e(t.title)}</h2>"]
    if t:
        parts.append(table(t))
        if t.notes:
            parts.append(bullets(t.notes, " class='notes'"))
    if datasets := dataset_table(results):
        parts += block(Table(datasets.columns, datasets.rows, datasets.title, notes=datasets.notes))
    if precision := precision_table(results):
        parts += block(precision)
        if stats.precision_ranks:
            parts += [f"<p>{PRECISION_RHO_CAPTION}</p>", table(precision_rho_table(stats))]
    return parts


def figure(f: Figure) -> str:
    b64 = base64.b64encode(f.png).decode("ascii")
    return (
        f"<figure><img alt='{e(f.caption)}' src='data:image/png;base64,{b64}'>"
        f"<figcaption>{e(f.caption)}</figcaption></figure>"
    )


def render_html(results: RunResults, figures: Sequence[Figure]) -> str:
    stats = statistics_of(results)
    success = success_section(results, stats)
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'>",
        f"<title>COLLAGE run {e(results.name)}</title><style>{_CSS}</style></head><body>",
        f"<h1>COLLAGE run <code>{e(results.name)}</code></h1>",
        f"<p>Started {e(results.started)}, finished {e(results.finished or '(unfinished)')}.</p>",
    ]
    parts += (
        block(success)
        if success
        else ["<h2>Success rate (%)</h2>", "<p>No evaluations in this run.</p>"]
    )
    parts += decision(results, stats)
    for t in difference_tables(results, stats):
        parts += block(t)
    parts += curves(results, stats)
    parts += hindsight(results, stats)
    parts += offline(results, stats)
    parts += weights(results, stats)
    parts += retrieved(results, stats)
    if policies := policy_table(results):
        parts.append(f"<h2>{e(policies.title)}</h2><p>{e(policies.caption)}</p>")
        parts.append(table(policies))
    parts.append("<h2>Figures</h2>")
    parts += [figure(f) for f in figures]
    parts.append(f"<h2>Run metadata</h2><h3>{e(stage_table(results).title)}</h3>")
    parts.append(table(stage_table(results)))
    parts += block(versions_table(results), 3)
    if results.notes:
        parts.append("<h3>Notes</h3><ul>" + "".join(f"<li>{e(n)}</li>" for n in results.notes))
        parts.append("</ul>")
    parts.append(f"<h3>Configuration</h3><pre>{e(results.config_text)}</pre>")
    parts.append("</body></html>")
    return "\n".join(parts)
