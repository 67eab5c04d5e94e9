"""The report as one self-contained HTML page (figures embedded as base64 PNGs)."""

from __future__ import annotations

import base64
import html
from collections.abc import Sequence

from collage.experiment.report.curves import html_curves
from collage.experiment.report.decision import html_decision
from collage.experiment.report.figures import Figure
from collage.experiment.report.format import _html_table, statistics_of
from collage.experiment.report.metadata import (
    _POLICY_HEADER,
    _STAGE_HEADER,
    POLICIES_CAPTION,
    policy_rows,
    stage_rows,
)
from collage.experiment.report.offline import html_offline
from collage.experiment.report.retrieved import html_compositions, html_datasets, html_precision
from collage.experiment.report.success import (
    _stats_notes,
    _success_rows,
    html_differences,
    success_caption,
    success_table,
)
from collage.experiment.report.weights import html_weights
from collage.experiment.results import (
    RunResults,
)

_CSS = """
body{font-family:system-ui,sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;margin:1em 0;font-size:14px}
th,td{border:1px solid #ccc;padding:4px 8px;text-align:right}
th:first-child,td:first-child{text-align:left}
th{background:#f3f3f3} figure{margin:1.5em 0} img{max-width:100%}
figcaption{font-size:13px;color:#555} pre{background:#f7f7f7;padding:1em;overflow:auto}
"""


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
