"""The report as Markdown (`report/report.md`, figures as PNG files beside it): the
sections' `Table`s drawn as pipe tables, bold as `**…**`, a subscript as `_sub`."""

from __future__ import annotations

from collections.abc import Sequence

from collage.experiment.report.curves import curve_caption, curve_tables
from collage.experiment.report.decision import decision_caption, decision_lines, ranking_table
from collage.experiment.report.figures import CURVES_PNG, Figure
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

PRECISION_RHO_CAPTION = (
    "Spearman ρ between COLLAGE's weights and the precision of each "
    "modality's set (ties: average ranks; undefined, not 0, when fewer than 3 "
    "modalities pair up or either side is constant):"
)


def cell(c: Cell) -> str:
    text = f"{c.text}_{c.sub}" if c.sub else c.text
    return f"**{text}**" if c.bold else text


def table(t: Table) -> str:
    out = ["| " + " | ".join(cell(c) for c in t.columns) + " |", "|" + "---|" * len(t.columns)]
    out += ["| " + " | ".join(cell(c) for c in r) + " |" for r in t.rows]
    return "\n".join(out)


def block(t: Table, level: int = 2) -> list[str]:
    """The table's heading (if titled), caption, the table and its notes as a list."""
    out = ["", f"{'#' * level} {t.title}"] if t.title else []
    out += ["", t.caption] if t.caption else []
    out += ["", table(t)]
    return out + (["", *(f"- {n}" for n in t.notes)] if t.notes else [])


def decision(results: RunResults, stats: Statistics) -> list[str]:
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
        table(ranking_table(stats)),
    ]


def curves(results: RunResults, stats: Statistics, figures: Sequence[Figure]) -> list[str]:
    tables = curve_tables(results, stats)
    if not tables:
        return []
    out = ["", "## Learning curves", "", curve_caption(results, stats)]
    if any(f.name == CURVES_PNG for f in figures):
        out += ["", f"![success against training steps]({CURVES_PNG})"]
    for success, diff in tables:
        out += block(success, 3) + (block(diff) if diff else [])
    return out


def hindsight(results: RunResults, stats: Statistics) -> list[str]:
    return [line for t in hindsight_tables(results, stats) for line in block(t)]


def offline(results: RunResults, stats: Statistics) -> list[str]:
    tables = offline_tables(results, stats)
    if not tables:
        return []
    out = ["", "## Offline evaluation (held-out target demonstrations)", ""]
    out += [offline_caption(results, stats)]
    if lines := validity_lines(stats):
        out += ["", "Against rollouts (Spearman, bootstrap over pairs):", ""]
        out += [f"- {line}" for line in lines]
    for scores, diff in tables:
        out += block(scores, 3) + (block(diff) if diff else [])
    return out


def weights(results: RunResults, stats: Statistics) -> list[str]:
    t = weights_table(results, stats)
    out = block(t) if t else ["", f"## {t.title}", "", "No COLLAGE weights in this run."]
    if results.weights:
        out += block(weights_explained_table(results), 3)
    if fallback := fallback_table(results):
        out += block(fallback)
    return out


def retrieved(results: RunResults, stats: Statistics) -> list[str]:
    t = composition_table(results)
    out = block(t) if t else ["", f"## {t.title}", "", "No retrieval in this run."]
    if datasets := dataset_table(results):
        out += block(datasets)
    if precision := precision_table(results):
        out += block(precision)
        if stats.precision_ranks:
            out += ["", PRECISION_RHO_CAPTION, "", table(precision_rho_table(stats))]
    return out


def render_markdown(results: RunResults, figures: Sequence[Figure]) -> str:
    stats = statistics_of(results)
    success = success_section(results, stats)
    out = [f"# COLLAGE run `{results.name}`", ""]
    out += [f"Started {results.started}, finished {results.finished or '(unfinished)'}."]
    out += (
        block(success)
        if success
        else ["", f"## {success.title}", "", "No evaluations in this run."]
    )
    out += decision(results, stats)
    for t in difference_tables(results, stats):
        out += block(t)
    out += curves(results, stats, figures)
    out += hindsight(results, stats)
    out += offline(results, stats)
    out += weights(results, stats)
    out += retrieved(results, stats)
    if policies := policy_table(results):
        out += block(policies)
    out += ["", "## Figures", ""]
    for f in figures:
        alt = f.caption.replace("[", "(").replace("]", ")")
        out += [f"![{alt}]({f.name})", "", f"*{f.caption}*", ""]
    out += ["## Run metadata"]
    out += [*block(stage_table(results), 3), "", *block(versions_table(results), 3)[1:]]
    if results.notes:
        out += ["", "### Notes", "", *(f"- {n}" for n in results.notes)]
    out += ["", "### Configuration", "", "```toml", results.config_text.rstrip(), "```", ""]
    return "\n".join(out)
