"""The run's metadata tables: time per stage and the final policies' folders."""

from __future__ import annotations

from collage.experiment.report.format import _label
from collage.experiment.report.tables import Table, table
from collage.experiment.results import (
    RunResults,
)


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


def policy_table(results: RunResults) -> Table:
    return table(_POLICY_HEADER, policy_rows(results), title="Policies", caption=POLICIES_CAPTION)


def stage_table(results: RunResults) -> Table:
    return table(_STAGE_HEADER, stage_rows(results), title="Time per stage")


def versions_table(results: RunResults) -> Table:
    return table(
        ["package", "version"],
        [[k, v] for k, v in results.versions.items()],
        title="Package versions",
    )
