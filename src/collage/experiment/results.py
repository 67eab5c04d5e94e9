"""What a run records for its report: `results.json` and the preview files beside it.

The runner writes these; `collage report` reads only these, so a report can be
rendered (again) from a run folder without the datasets or the models.

Layout of a run folder:
  results.json           RunResults (below), with a `statistics` section
                         (collage.experiment.stats) computed from its records on save
  previews/<task>.npz    per target segment: its frames, its top matches per retrieved
                         set, and why a set shows none
  report/report.md, report/report.html, report/*.png
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import TypeAdapter, ValidationError

from collage.atomic import atomic_file
from collage.errors import UserError
from collage.experiment.precision import SetPrecision
from collage.experiment.records import EvalRecord, OfflineRecord, TaskWeights
from collage.experiment.stats import VERSION, Statistics, compute_statistics
from collage.settings import describe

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

    target: [n, H, W, 3] uint8. frames[i]: [n, H, W, 3] uint8 for matches[i]. segment:
    its index in the target's segments (segments.json). notes: per retrieved set shown
    without a match for this segment, why (computed by the preview stage).
    """

    task: str
    episode_key: str
    start: int
    end: int
    target: np.ndarray
    matches: tuple[PreviewMatch, ...]
    frames: tuple[np.ndarray, ...]
    segment: int = 0
    notes: Mapping[str, str] = field(default_factory=dict)

    def meta(self) -> dict[str, Any]:
        return {
            "task": self.task,
            "episode_key": self.episode_key,
            "start": self.start,
            "end": self.end,
            "segment": self.segment,
            "matches": [dataclasses.asdict(m) for m in self.matches],
            "notes": dict(self.notes),
        }

    def save(self, path: Path) -> None:
        save_previews(path, [self])

    @classmethod
    def load(cls, path: Path) -> Preview:
        """A preview file's first segment (see `load_previews`)."""
        return load_previews(path)[0]


def save_previews(path: Path, previews: list[Preview]) -> None:
    """One file of every previewed segment: meta {"segments": [...]}, arrays s<j>_target
    and s<j>_match_<i>."""
    arrays: dict[str, np.ndarray] = {}
    for j, p in enumerate(previews):
        arrays[f"s{j}_target"] = p.target
        arrays |= {f"s{j}_match_{i}": f for i, f in enumerate(p.frames)}
    meta = {"segments": [p.meta() for p in previews]}
    with atomic_file(path, overwrite=True) as tmp, open(tmp, "wb") as fh:
        np.savez_compressed(fh, meta=np.array(json.dumps(meta)), **arrays)


def _preview(meta: Mapping[str, Any], z: Any, prefix: str) -> Preview:
    matches = tuple(PreviewMatch(**m) for m in meta["matches"])
    return Preview(
        task=meta["task"],
        episode_key=meta["episode_key"],
        start=int(meta["start"]),
        end=int(meta["end"]),
        target=np.asarray(z[f"{prefix}target"]),
        matches=matches,
        frames=tuple(np.asarray(z[f"{prefix}match_{i}"]) for i in range(len(matches))),
        segment=int(meta.get("segment", 0)),
        notes={str(k): str(v) for k, v in meta.get("notes", {}).items()},
    )


def load_previews(path: Path) -> list[Preview]:
    """The previews of one file (a file of one segment from an older run reads as one); a
    file that is not one (any file results.json names) is a `UserError` line, never a
    traceback."""
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            if "segments" not in meta:  # written before every segment was previewed
                return [_preview(meta, z, "")]
            return [_preview(m, z, f"s{j}_") for j, m in enumerate(meta["segments"])]
    except (OSError, ValueError, KeyError, TypeError, RecursionError, zipfile.BadZipFile) as err:
        raise UserError(
            f"{path}: not a readable preview file ({type(err).__name__}: {err})"
        ) from None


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
        """The run's results.json, checked as untrusted input: the types of every known
        field, and every path it names inside the run folder; any problem is one
        `UserError` line naming the file."""
        path = Path(run_dir) / RESULTS_FILE
        if not path.is_file():
            raise UserError(f"{run_dir}: not a run folder (no {RESULTS_FILE})")
        results = _parse(path)
        for what, rel in results.paths():
            _check_inside(Path(run_dir), rel, f"{path}: {what}")
        return results

    def paths(self) -> list[tuple[str, str]]:
        """(what, path relative to the run folder) for every file this record names."""
        out = [(f"previews.{task}", rel) for task, rel in self.previews.items()]
        out += [(f"policies[{i}].checkpoint", p.checkpoint) for i, p in enumerate(self.policies)]
        return out


@functools.cache
def _adapter() -> TypeAdapter[RunResults]:
    return TypeAdapter(RunResults)


def _parse(path: Path) -> RunResults:
    """results.json's RunResults, every field's type checked (pydantic, strict: a string
    is never a number); a statistics section of another version is dropped (recomputed)."""
    try:
        raw = json.loads(path.read_text())
        if not isinstance(raw, dict):
            kind = type(raw).__name__ if raw is not None else "null"
            raise ValueError(f"it holds {kind}, not a JSON object")
        stats = raw.get("statistics")
        current = isinstance(stats, dict) and stats.get("version") == VERSION
        blob = json.dumps({**raw, "statistics": stats if current else None})
        return _adapter().validate_json(blob, strict=True)
    except ValidationError as err:
        where = describe(err, RunResults, "").lstrip(".: ")  # "<key path>: <problem>"
        raise UserError(f"{path}: not a valid results file ({where})") from None
    except RecursionError:
        raise UserError(f"{path}: not a valid results file (nested too deeply)") from None
    except (UnicodeDecodeError, ValueError) as err:  # JSONDecodeError is a ValueError
        raise UserError(f"{path}: not a valid results file ({err})") from None


def _check_inside(run_dir: Path, rel: str, where: str) -> None:
    """A path results.json names must stay in the run folder once symlinks are followed:
    the file is shared and read by `collage report`, which must not read /etc/passwd."""
    root = run_dir.resolve()
    if not (root / rel).resolve().is_relative_to(root):
        raise UserError(f"{where}: {rel!r} lies outside the run folder; refusing to read it")
