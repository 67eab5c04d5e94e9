"""Where the retrieved data came from: by source task, by dataset and embodiment, and
each set's precision against the relevant prior tasks."""

from __future__ import annotations

from collections import Counter

from collage.experiment.precision import OWN_TASK
from collage.experiment.report.format import (
    _fmt_weight,
    _share,
    _top_sources,
    fmt_precision_rho,
)
from collage.experiment.report.tables import Table, table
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


def precision_rows(results: RunResults) -> list[list[str]]:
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
                p.task,
                p.retrieval,
                relevant,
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


def precision_table(results: RunResults) -> Table:
    return table(
        _PRECISION_HEADER,
        precision_rows(results),
        title="Retrieval precision (task labels)",
        caption=PRECISION_CAPTION,
    )


def precision_rho_table(stats: Statistics) -> Table:
    return table(
        ["Target", "ρ (weights, precision)"],
        [[r.task, fmt_precision_rho(r)] for r in stats.precision_ranks],
    )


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


def composition_table(results: RunResults) -> Table:
    """Retrieved data by source task, with the fallbacks retrieval took as notes."""
    return table(
        ["Target", "Retrieved set", "matches", "frames", "largest sources"],
        [
            [
                c.task,
                c.retrieval,
                str(sum(c.counts.values())),
                str(c.frames),
                _top_sources(c.counts),
            ]
            for c in results.compositions
        ],
        title="Retrieved data by source task",
        notes=fallback_notes(results),
    )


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


DATASETS_CAPTION = (
    'Every source dataset of each set (none folded into "others"); embodiment: '
    "LeRobot's robot_type, robomimic's robots, an RLDS dataset's builder name."
)


def dataset_table(results: RunResults) -> Table:
    """By source dataset and embodiment; another embodiment's share as a warning note."""
    return table(
        _DATASET_HEADER,
        dataset_rows(results),
        title="Retrieved data by dataset and embodiment",
        caption=DATASETS_CAPTION,
        notes=[f"Warning: {w}" for w in embodiment_warnings(results)],
    )
