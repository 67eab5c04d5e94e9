"""What `collage info` reports: counts, tasks, keys with per-step shapes, camera resolutions."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from collage.data import lfs
from collage.data.episode import Dataset
from collage.data.lazy import episode_infos
from collage.progress import track


def ee_pos_note(ds: Dataset) -> str | None:
    """A warning when ee_pos is a state's first three entries (no end-effector key), else
    None. `segment` and the experiment runner print it; `info` shows it."""
    info = ds.meta.get("ee_pos") or {}
    if not info.get("from_state"):
        return None
    keys = ", ".join(info.get("keys") or ["a state"])
    return (
        f"no end-effector position key: ee_pos is the first 3 entries of {keys} "
        "(joint angles on a joint-space robot, where segmenting at end-effector pauses "
        "finds none and cuts fixed-length pieces); name the key with --ee-pos-key "
        "([data].ee_pos_keys in a config)"
    )


def missing_text(ds: Dataset, *, limit: int = 3, key: str = "missing_files") -> str | None:
    """The absent files a reader found (`Dataset.meta[key]`: episode -> paths) as one
    line: a few paths, a count for the rest (each file once: v3.0 episodes share files),
    the path templates used and, when a template's top folder does not exist, the folders
    that do, or where files of those names lie (`meta["missing_hint"]`). None when none."""
    missing: dict[str, list[str]] = ds.meta.get(key) or {}
    if not missing:
        return None
    files = list(dict.fromkeys(f for paths in missing.values() for f in paths))
    root = Path(ds.path)
    shown = ", ".join(_rel(f, root) for f in files[:limit])
    more = f" and {len(files) - limit} more" if len(files) > limit else ""
    text = f"{len(files)} file(s) absent for {len(missing)} episode(s): {shown}{more}"
    if pointers := sum(lfs.is_pointer(f) for f in dict.fromkeys(files)):
        text += f" ({pointers} of them Git LFS pointers: run `git lfs pull` where it was cloned)"
    templates = ds.meta.get("path_templates") or {}
    if templates:
        text += "; looked for " + ", ".join(f"{k} at {v}" for k, v in templates.items())
        for tpl in templates.values():
            top = tpl.split("/", 1)[0]
            if "{" not in top and root.is_dir() and not (root / top).is_dir():
                have = sorted(p.name for p in root.iterdir() if p.is_dir())
                text += f" (no folder {top}/ under {root}; it has {', '.join(have) or 'none'})"
                break
    if hint := ds.meta.get("missing_hint"):
        text += f"; {hint}"
    return text


def missing_advice(ds: Dataset, *, skip: str, cameras: str) -> str:
    """What reads a dataset with absent files, for what is absent: `skip` (the flag or
    key leaving episodes out) always, `cameras` (choosing cameras) only when videos are
    absent; absent data files hold the actions, so no camera choice reads them."""
    advice = f"{skip} leaves those episodes out"
    if cams := ds.meta.get("missing_cameras"):
        advice += (
            f", {cameras} reads without the cameras whose videos are absent ({', '.join(cams)})"
        )
    if data := ds.meta.get("missing_data_files"):
        advice += f"; {len(data)} data file(s) are absent, and no camera choice reads those"
    return advice


def _absent(missing: dict[str, list[str]] | None) -> list[str]:
    """Every absent file of `Dataset.meta["missing_files"]` (episode -> paths), once each."""
    return list(dict.fromkeys(f for paths in (missing or {}).values() for f in paths))


def _rel(path: str, root: Path) -> str:
    try:
        return Path(path).relative_to(root).as_posix()
    except ValueError:
        return path


def _shape_list(shapes: set[tuple[int, ...]]) -> list[list[int]]:
    return [list(s) for s in sorted(shapes)]


@dataclass
class DatasetSummary:
    path: str
    format: str
    episodes: int = 0
    frames: int = 0
    min_length: int = 0
    max_length: int = 0
    tasks: Counter[str] = field(default_factory=Counter)
    actions: set[tuple[int, ...]] = field(default_factory=set)
    ee_pos: set[tuple[int, ...]] = field(default_factory=set)
    low_dim: dict[str, set[tuple[int, ...]]] = field(default_factory=dict)
    cameras: dict[str, dict[str, set[tuple[int, ...]]]] = field(default_factory=dict)
    camera_episodes: Counter[str] = field(default_factory=Counter)
    camera_missing: Counter[str] = field(default_factory=Counter)  # episodes lacking files
    ee_keys: Counter[str] = field(default_factory=Counter)
    ee_from_state: bool = False
    extras: Counter[str] = field(default_factory=Counter)  # episodes with rewards, ...
    fps: float | None = None
    fps_source: str = ""
    instruction_source: list[str] = field(default_factory=list)
    masks: dict[str, int] = field(default_factory=dict)  # robomimic filter key -> demos
    splits: dict[str, int] = field(default_factory=dict)  # RLDS split -> shards
    split: str | None = None  # the RLDS split read
    absent_splits: list[str] = field(default_factory=list)  # declared, no shard
    missing: str | None = None  # `missing_text` of the files absent
    skipped: str | None = None  # ... of the episodes --skip-missing left out
    missing_files: list[str] = field(default_factory=list)  # every absent file
    skipped_episodes: list[str] = field(default_factory=list)  # keys --skip-missing left out

    def to_json(self) -> dict[str, Any]:
        """One JSON object; `tasks` maps task (or instruction) to its episode count."""
        return {
            "path": self.path,
            "format": self.format,
            "episodes": self.episodes,
            "frames": self.frames,
            "episode_length": {"min": self.min_length, "max": self.max_length},
            "ee_pos": {"keys": sorted(self.ee_keys), "from_state": self.ee_from_state},
            "fps": self.fps,
            "fps_source": self.fps_source or None,
            "instruction_source": self.instruction_source,
            "extras": dict(sorted(self.extras.items())),
            "masks": self.masks,
            "splits": {"read": self.split, "shards": self.splits, "absent": self.absent_splits},
            # Lists for machines; the sentences (with the templates tried) in `notes`.
            "missing_files": self.missing_files,
            "skipped": self.skipped_episodes,
            "notes": {k: v for k, v in (("missing", self.missing), ("skipped", self.skipped)) if v},
            "tasks": dict(sorted(self.tasks.items(), key=lambda kv: (-kv[1], kv[0]))),
            "keys": {
                "actions": _shape_list(self.actions),
                "ee_pos": _shape_list(self.ee_pos),
                **{f"low_dim/{k}": _shape_list(v) for k, v in sorted(self.low_dim.items())},
            },
            "cameras": {
                name: {
                    "episodes": self.camera_episodes[name],
                    "resolution": sorted(
                        {
                            tuple(shape[:2])
                            for stream in ("rgb", "depth")
                            for shape in streams.get(stream, ())
                        }
                    ),
                    **{
                        stream: _shape_list(streams[stream])
                        for stream in ("rgb", "depth", "segmentation")
                        if stream in streams
                    },
                    **(
                        {"missing_files": self.camera_missing[name]}
                        if self.camera_missing[name]
                        else {}
                    ),
                }
                for name, streams in sorted(self.cameras.items())
            },
        }

    def to_text(self) -> str:
        j = self.to_json()
        lines = [
            f"{self.path}  ({self.format})",
            f"episodes: {self.episodes}   frames: {self.frames}   "
            f"length: {self.min_length}..{self.max_length}",
            f"ee_pos: {self._ee_text()}",
            f"fps: {f'{self.fps:g} ({self.fps_source})' if self.fps else 'not recorded'}",
            "also: "
            + (
                ", ".join(f"{k} ({n} episodes)" for k, n in sorted(self.extras.items()))
                or "no rewards, dones or states"
            ),
            f"instructions from: {', '.join(self.instruction_source) or '?'}",
        ]
        if self.masks:
            lines.append(
                "filter keys (mask/, --split): "
                + ", ".join(f"{k} ({n} demos)" for k, n in self.masks.items())
            )
        if self.splits:
            lines.append(
                "splits (--split): "
                + ", ".join(
                    f"{k or '(unnamed)'} ({n} shards{', read' if k == self.split else ''})"
                    for k, n in self.splits.items()
                )
                + (
                    f"; declared but absent: {', '.join(self.absent_splits)}"
                    if self.absent_splits
                    else ""
                )
            )
        if self.missing:
            lines.append(f"MISSING: {self.missing}")
        if self.skipped:
            lines.append(f"skipped (--skip-missing): {self.skipped}")
        lines.append(f"tasks: {len(self.tasks)}")
        lines += [f"  {n:6d}  {task}" for task, n in j["tasks"].items()]
        lines.append("keys (per-step shape):")
        lines += [f"  {k}: {' | '.join(str(tuple(s)) for s in v)}" for k, v in j["keys"].items()]
        lines.append("cameras:")
        for name, info in j["cameras"].items():
            streams = ", ".join(
                f"{stream} {' | '.join('x'.join(map(str, s)) for s in shapes)}"
                for stream, shapes in info.items()
                if stream not in ("episodes", "resolution", "missing_files")
            )
            missing = (
                f"; MISSING: its files are absent for {info['missing_files']} episodes"
                if info.get("missing_files")
                else ""
            )
            lines.append(f"  {name}: {streams}  ({info['episodes']} episodes{missing})")
        if not j["cameras"]:
            lines.append("  (none)")
        return "\n".join(lines)

    def _ee_text(self) -> str:
        keys = ", ".join(sorted(self.ee_keys)) or "?"
        if not self.ee_from_state:
            return keys
        return (
            f"first 3 entries of {keys} (no end-effector key found: on a joint-space "
            "robot these are joint angles; name the key with --ee-pos-key)"
        )


def summarize(ds: Dataset, *, progress: bool = True) -> DatasetSummary:
    """Describe every episode from the reader's index (no pixels, usually no arrays)."""
    s = DatasetSummary(path=ds.path, format=ds.format)
    lengths = []
    for info in track(
        episode_infos(ds),
        total=len(ds),
        desc="scanning",
        unit="ep",
        leave=False,
        disable=None if progress else True,
    ):
        lengths.append(info.length)
        s.tasks[info.task] += 1
        s.actions.add(info.actions)
        s.ee_pos.add(info.ee_pos)
        if info.ee_pos_key:
            s.ee_keys[info.ee_pos_key] += 1
        s.ee_from_state |= info.ee_from_state
        s.extras.update(info.extras)
        for name in info.missing_cameras:
            s.camera_missing[name] += 1
        for k, shape in info.low_dim.items():
            s.low_dim.setdefault(k, set()).add(shape)
        for name, streams in info.cameras.items():
            s.camera_episodes[name] += 1
            entry = s.cameras.setdefault(name, {})
            for stream, shape in streams.items():
                entry.setdefault(stream, set()).add(shape)
    meta_ee = ds.meta.get("ee_pos") or {}
    if not s.ee_keys and meta_ee:  # episodes described by building them know no key
        s.ee_keys.update({k: 0 for k in meta_ee.get("keys", [])})
        s.ee_from_state = bool(meta_ee.get("from_state"))
    s.fps = ds.meta.get("fps")
    s.fps_source = str(ds.meta.get("fps_source") or "")
    s.instruction_source = list(ds.meta.get("instruction_source") or [])
    s.masks = {k: len(v) for k, v in sorted((ds.meta.get("masks") or {}).items())}
    s.splits = dict(ds.meta.get("splits") or {})
    s.split = ds.meta.get("split")
    s.absent_splits = list(ds.meta.get("absent_splits") or [])
    s.missing = missing_text(ds)
    s.skipped = missing_text(ds, key="skipped", limit=10)
    s.missing_files = _absent(ds.meta.get("missing_files"))
    s.skipped_episodes = list(ds.meta.get("skipped") or {})
    s.episodes = len(lengths)
    s.frames = int(sum(lengths))
    s.min_length = min(lengths, default=0)
    s.max_length = max(lengths, default=0)
    return s
