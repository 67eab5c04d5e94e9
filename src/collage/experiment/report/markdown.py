"""The report as Markdown (`report/report.md`, figures as PNG files beside it)."""

from __future__ import annotations

from collections.abc import Sequence

from collage.experiment.report.curves import md_curves
from collage.experiment.report.decision import md_decision
from collage.experiment.report.figures import Figure
from collage.experiment.report.format import (
    _fmt_weight,
    _label,
    _md_table,
    _top_sources,
    fmt_rho,
    statistics_of,
)
from collage.experiment.report.metadata import (
    _POLICY_HEADER,
    _STAGE_HEADER,
    POLICIES_CAPTION,
    policy_rows,
    stage_rows,
)
from collage.experiment.report.offline import md_offline
from collage.experiment.report.retrieved import fallback_notes, md_datasets, md_precision
from collage.experiment.report.success import (
    _stats_notes,
    _success_rows,
    md_differences,
    success_caption,
    success_table,
)
from collage.experiment.report.weights import (
    FALLBACK,
    FALLBACK_CAPTION,
    WEIGHTS_EXPLAINED_CAPTION,
    _rank,
    weight_warnings,
    weights_by_task,
    weights_caption,
    weights_explained_rows,
)
from collage.experiment.results import (
    RunResults,
)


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
