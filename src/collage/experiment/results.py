"""What a run records for its report: `results.json` and the preview files beside it.

The runner writes these; `collage report` reads only these, so a report can be
rendered (again) from a run folder without the datasets or the models.

Layout of a run folder:
  results.json           RunResults (below), with a `statistics` section
                         (collage.experiment.stats) computed from its records on save
  previews/<task>.npz    target segment frames and top matches per retrieved set
  report/report.md, report/report.html, report/*.png
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from collage.atomic import atomic_file
from collage.errors import UserError
from collage.experiment.precision import SetPrecision
from collage.experiment.records import EvalRecord, OfflineRecord, TaskWeights
from collage.experiment.stats import VERSION, Statistics, compute_statistics

RESULTS_FILE = "results.json"
PREVIEW_DIR = "previews"

__all__ = ["EvalRecord", "OfflineRecord", "TaskWeights"]  # defined in records (stats reads them)


@dataclass(frozen=True)
class StageTime:
    """One stage execution; `seconds` is what it took when computed (also when reused)."""

    stage: str
    seconds: float
    cached: bool
    key: str = ""
    task: str = ""
    method: str = ""
    seed: int | None = None
    detail: str = ""
    # CPU of the process that ran the stage (all its threads), the children it reaped and
    # the simulator workers it used (they report theirs: collage.cputime).
    cpu_seconds: float = 0.0


@dataclass(frozen=True)
class PolicyRef:
    """Where a final policy is in the run folder (its `policies/...` checkpoint folder;
    the full record is in outputs.json: collage.experiment.outputs)."""

    task: str
    method: str
    seed: int
    checkpoint: str  # relative to the run folder
    link: str = "hardlink"  # or "copy": how its files got there


@dataclass(frozen=True)
class Composition:
    """Make-up of one retrieved set: number of matches per source (prior) task, and the
    fallbacks its retrieval took (`notes`: language below its threshold, fewer than K, a
    per-state budget cut through ties)."""

    task: str
    retrieval: str
    counts: Mapping[str, int]
    frames: int = 0
    notes: tuple[str, ...] = ()
    # matches per prior dataset (a prior of several paths has several), each dataset's
    # embodiment from its metadata ("" where it has none) and the target's
    by_dataset: Mapping[str, int] = field(default_factory=dict)
    embodiments: Mapping[str, str] = field(default_factory=dict)
    target_embodiment: str = ""


@dataclass(frozen=True)
class PreviewMatch:
    retrieval: str
    rank: int
    source_task: str
    episode_key: str
    start: int
    end: int
    cost: float


@dataclass(frozen=True)
class Preview:
    """A target segment's frames beside its top matches per retrieved set.

    target: [n, H, W, 3] uint8. frames[i]: [n, H, W, 3] uint8 for matches[i].
    """

    task: str
    episode_key: str
    start: int
    end: int
    target: np.ndarray
    matches: tuple[PreviewMatch, ...]
    frames: tuple[np.ndarray, ...]

    def save(self, path: Path) -> None:
        meta = {
            "task": self.task,
            "episode_key": self.episode_key,
            "start": self.start,
            "end": self.end,
            "matches": [dataclasses.asdict(m) for m in self.matches],
        }
        arrays = {f"match_{i}": f for i, f in enumerate(self.frames)}
        with atomic_file(path, overwrite=True) as tmp, open(tmp, "wb") as fh:
            np.savez_compressed(fh, target=self.target, meta=np.array(json.dumps(meta)), **arrays)

    @classmethod
    def load(cls, path: Path) -> Preview:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            matches = tuple(PreviewMatch(**m) for m in meta["matches"])
            frames = tuple(np.asarray(z[f"match_{i}"]) for i in range(len(matches)))
            target = np.asarray(z["target"])
        return cls(
            task=meta["task"],
            episode_key=meta["episode_key"],
            start=int(meta["start"]),
            end=int(meta["end"]),
            target=target,
            matches=matches,
            frames=frames,
        )


@dataclass
class RunResults:
    """Everything the report shows. Lists are appended to as stages finish."""

    name: str
    config_text: str
    config: dict[str, Any]
    versions: dict[str, str]
    tasks: list[str]
    methods: list[str]
    seeds: list[int]
    started: str = ""
    finished: str = ""
    # the final policies' rollouts (step = [policy.train].steps)
    evaluations: list[EvalRecord] = field(default_factory=list)
    # learning curves: rollouts of the trainings' snapshots before the last step
    # ([eval].at_steps), one record per task × method × seed × step
    curve: list[EvalRecord] = field(default_factory=list)
    # offline evaluation ([eval].offline): every fold's policies on its held-out demo
    offline: list[OfflineRecord] = field(default_factory=list)
    weights: list[TaskWeights] = field(default_factory=list)
    compositions: list[Composition] = field(default_factory=list)
    previews: dict[str, str] = field(default_factory=dict)  # task -> path relative to run dir
    stage_times: list[StageTime] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    # retrieval precision against task labels, per target × retrieved set
    # (collage.experiment.precision); empty where no target has relevant prior tasks
    precision: list[SetPrecision] = field(default_factory=list)
    # the final policies at their names (policies/<task>/<method>-seed<k>), in plan order
    policies: list[PolicyRef] = field(default_factory=list)
    # collage.experiment.stats over the records above: computed by save() (so results.json
    # carries every number the report shows); None until then, and for files written
    # before statistics were recorded (or by another statistics version).
    statistics: Statistics | None = None

    def save(self, run_dir: Path) -> Path:
        self.statistics = compute_statistics(self)
        path = Path(run_dir) / RESULTS_FILE
        with atomic_file(path, overwrite=True) as tmp:
            tmp.write_text(json.dumps(dataclasses.asdict(self), indent=1))
        return path

    @classmethod
    def load(cls, run_dir: str | os.PathLike[str]) -> RunResults:
        path = Path(run_dir) / RESULTS_FILE
        if not path.is_file():
            raise UserError(f"{run_dir}: not a run folder (no {RESULTS_FILE})")
        try:
            raw = json.loads(path.read_text())
            if not isinstance(raw, dict):
                raise TypeError(
                    f"it holds {type(raw).__name__ if raw is not None else 'null'}"
                    ", not a JSON object"
                )
            stats = raw.get("statistics")
            current = isinstance(stats, dict) and stats.get("version") == VERSION
            return cls(
                **{
                    **raw,
                    "statistics": Statistics.from_dict(stats) if current else None,
                    "evaluations": [EvalRecord.from_json(r) for r in raw.get("evaluations", [])],
                    "curve": [EvalRecord.from_json(r) for r in raw.get("curve", [])],
                    "offline": [OfflineRecord(**r) for r in raw.get("offline", [])],
                    "weights": [TaskWeights(**r) for r in raw.get("weights", [])],
                    "compositions": [
                        Composition(**{**r, "notes": tuple(r.get("notes", ()))})
                        for r in raw.get("compositions", [])
                    ],
                    "stage_times": [StageTime(**r) for r in raw.get("stage_times", [])],
                    "precision": [
                        SetPrecision(**{**r, "relevant": tuple(r["relevant"])})
                        for r in raw.get("precision", [])
                    ],
                    "policies": [PolicyRef(**r) for r in raw.get("policies", [])],
                }
            )
        except (json.JSONDecodeError, TypeError, KeyError, ValueError, AttributeError) as err:
            raise UserError(f"{path}: not a valid results file ({err})") from None
