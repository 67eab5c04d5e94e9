"""Where the retrieved data came from: by source task, by dataset and embodiment, and
each set's precision against the relevant prior tasks."""

from __future__ import annotations

import html
from collections import Counter

from collage.experiment.precision import OWN_TASK
from collage.experiment.report.format import (
    _fmt_weight,
    _html_table,
    _md_table,
    _share,
    _top_sources,
    fmt_precision_rho,
)
from collage.experiment.report.weights import weights_by_task
from collage.experiment.results import (
    Composition,
    RunResults,
)
from collage.experiment.stats import (
    Statistics,
)

OTHERS_FRACTION = 0.10  # the paper groups source tasks under 10% as "others"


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


def fallback_notes(results: RunResults) -> list[str]:
    """The fallbacks each retrieved set's retrieval took, as "target / set: note" lines
    (shown under the table of retrieved data)."""
    return [f"{c.task} / {c.retrieval}: {n}" for c in results.compositions for n in c.notes]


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
