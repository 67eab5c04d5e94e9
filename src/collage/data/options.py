"""Reader options shared by every format: key names, cameras, image orientation."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Annotated, Any, Literal, get_args

import numpy as np
from pydantic import Field

from collage.errors import UserError
from collage.settings import settings

Orientation = Literal["as-stored", "rotate-180", "flip-vertical"]
ORIENTATIONS: tuple[str, ...] = get_args(Orientation)
DEFAULT_EE_POS_KEYS: tuple[str, ...] = ("ee_pos", "robot0_eef_pos", "eef_pos")
DEFAULT_STATE_KEYS: tuple[str, ...] = ("state", "cartesian_position")
DEFAULT_ACTION_KEYS: tuple[str, ...] = ("actions", "action")
DEFAULT_INSTRUCTION_KEYS: tuple[str, ...] = (
    "language_instruction",
    "natural_language_instruction",
    "instruction",
    "task",
)


@settings
@dataclass(frozen=True)
class ReaderKeys:
    """How every dataset of a run is read: the keys of the experiment config's `[data]`
    (`collage.experiment.config.FilesDataConfig` has these fields) and the reader flags
    of every command that opens a dataset (`collage.commands.reader_options`), with
    these descriptions as their help. Empty keeps the reader's default."""

    cameras: Annotated[
        tuple[str, ...],
        Field(
            description="Load only this camera (repeatable; default: all). A name the data "
            "lacks is an error listing the cameras it has."
        ),
    ] = ()
    image_orientation: Annotated[
        Orientation,
        Field(description="Turn frames on read; LIBERO stores them upside down (rotate-180)."),
    ] = "as-stored"
    ee_pos_keys: Annotated[
        tuple[str, ...],
        Field(
            description="End-effector position key (repeatable, first present wins). Default: "
            "ee_pos, robot0_eef_pos, eef_pos, else the first 3 entries of a state "
            "(state_keys); naming a key turns that fallback off."
        ),
    ] = ()
    state_keys: Annotated[
        tuple[str, ...],
        Field(
            description="State whose first 3 entries are the end-effector xyz, used when no "
            "end-effector key exists (repeatable; default: state, cartesian_position)."
        ),
    ] = ()
    action_keys: Annotated[
        tuple[str, ...],
        Field(description="Action key (repeatable, first present wins; default: actions, action)."),
    ] = ()
    instruction_keys: Annotated[
        tuple[str, ...],
        Field(
            description="RLDS: the feature holding the instruction (repeatable; default: "
            "language_instruction, natural_language_instruction, instruction, task)."
        ),
    ] = ()
    split: Annotated[
        str,
        Field(
            description="RLDS/TFDS: read only this split's shards; robomimic HDF5: only the "
            "demos of this filter key (mask/NAME), as robomimic does."
        ),
    ] = ""


@settings
@dataclass(frozen=True, kw_only=True)
class Selection:
    """Which episodes of a dataset are read, and where a LeRobot dataset's files are when
    its own templates miss them: the keys of each `[data]` entry
    (`collage.experiment.config.DataEntry` has these fields) and the selection flags."""

    tasks: Annotated[
        Annotated[tuple[str, ...], Field(min_length=1)] | None,
        Field(description="Keep only episodes with this instruction or task (repeatable)."),
    ] = None
    exclude_tasks: Annotated[
        Annotated[tuple[str, ...], Field(min_length=1)] | None,
        Field(description="Leave out episodes with this instruction or task (repeatable)."),
    ] = None
    episodes: Annotated[
        str,
        Field(
            description="Keep only these episodes: indices and ranges, e.g. 0-9,12 (positions "
            "as `collage info` counts them; LeRobot: episode_index)."
        ),
    ] = ""
    skip_missing: Annotated[
        bool,
        Field(
            description="Leave out episodes whose files are absent (listing them) instead of "
            "failing."
        ),
    ] = False
    data_path_template: Annotated[
        str,
        Field(
            description="LeRobot: replaces meta/info.json's data_path template, e.g. "
            "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet."
        ),
    ] = ""
    video_path_template: Annotated[
        str,
        Field(description="LeRobot: replaces meta/info.json's video_path template."),
    ] = ""


MAX_RANGE = 10_000_000  # one --episodes range; a typo must not allocate gigabytes


@dataclass(frozen=True)
class ReaderOptions:
    """How readers map a file's keys onto an `Episode`.

    Key names are matched relative to the format's observation namespace
    (HDF5 `obs/<name>`, RLDS `observation/<name>`, LeRobot `observation.<name>` or a
    top-level `<name>`).

    ee_pos_keys: candidates for a [T, 3] end-effector position; first present wins.
        None (the default) tries `DEFAULT_EE_POS_KEYS` and then falls back to the first
        three entries of a state (`state_keys`); naming keys turns the fallback off, so a
        misspelt key fails instead of silently becoming state[:3].
    state_keys: the fallback when no ee_pos key exists: a state vector whose first three
        entries are the end-effector xyz (Bridge `state`, DROID `cartesian_position`,
        LeRobot `observation.state`). On a joint-space robot these are joint angles:
        readers record it in `Dataset.meta["ee_pos"]`, `collage info` shows it.
    action_keys: candidates for the [T, A] action array.
    instruction_keys: candidates for the language instruction (RLDS step or
        episode_metadata features).
    cameras: camera names to load (None: all); naming an absent camera is an error.
    split: RLDS/TFDS: read shards of this split (e.g. "train"); None reads the folder's
        only split, else "train" with a note naming the others (`collage.data.rlds_splits`).
    verify_checksums: RLDS/TFDS only: check each TFRecord's crc32c while indexing.
    image_orientation: applied to every pixel stream on read. LIBERO stores frames
        upside down; pass "rotate-180" (or "flip-vertical") to see them upright.
        The default keeps frames as stored: nothing is ever flipped silently.
    episodes: keep only these episodes (positions in the reader's order, 0-based, as
        `collage info` counts them, after `split`; LeRobot: the episode_index). None
        keeps all.
    tasks: keep only episodes whose instruction (or task name) is one of these.
    exclude_tasks: leave out episodes whose instruction (or task name) is one of these.
    skip_missing: leave out episodes whose files are absent (LeRobot videos or data
        files) instead of failing when they are read; the reader lists them.
    camera_map: (run name, dataset name) pairs: the dataset's camera `dataset name` is
        called `run name` in the episodes read (`open_dataset` renames them; `cameras`
        still names the dataset's cameras). A source camera the data lacks is an error.
    data_path_template / video_path_template: LeRobot only: replace info.json's
        `data_path` / `video_path` (same fields, e.g. `{episode_chunk:03d}`), for a dataset
        whose template does not match where its files lie. None keeps info.json's.
    An empty `cameras` tuple loads no camera at all (low-dimensional data only).
    `split` also selects a robomimic HDF5 file's filter key (`mask/<split>`), as
    robomimic's `filter_key` does.
    """

    ee_pos_keys: tuple[str, ...] | None = None
    state_keys: tuple[str, ...] = DEFAULT_STATE_KEYS
    action_keys: tuple[str, ...] = DEFAULT_ACTION_KEYS
    instruction_keys: tuple[str, ...] = DEFAULT_INSTRUCTION_KEYS
    cameras: tuple[str, ...] | None = None
    image_orientation: Orientation = "as-stored"
    split: str | None = None
    verify_checksums: bool = True
    episodes: tuple[int, ...] | None = None
    tasks: tuple[str, ...] | None = None
    skip_missing: bool = False
    exclude_tasks: tuple[str, ...] | None = None
    # pairs, not a dict: the options stay hashable and their JSON (a stage key) ordered
    camera_map: tuple[tuple[str, str], ...] = ()
    data_path_template: str | None = None
    video_path_template: str | None = None

    def __post_init__(self) -> None:
        if self.image_orientation not in ORIENTATIONS:
            raise UserError(
                f"image_orientation: {self.image_orientation!r} is not one of "
                f"{', '.join(ORIENTATIONS)}"
            )
        for name in (
            "ee_pos_keys",
            "state_keys",
            "action_keys",
            "instruction_keys",
            "cameras",
            "tasks",
            "episodes",
            "exclude_tasks",
        ):
            value = getattr(self, name)
            if isinstance(value, str):  # a bare string would be iterated per character
                object.__setattr__(self, name, (value,))
            elif isinstance(value, list):
                object.__setattr__(self, name, tuple(value))
        pairs = self.camera_map
        pairs = pairs.items() if isinstance(pairs, dict) else pairs  # JSON gives lists
        object.__setattr__(self, "camera_map", tuple(sorted((str(a), str(b)) for a, b in pairs)))
        sources = [b for _, b in self.camera_map]
        if len(set(sources)) != len(sources):
            raise UserError(f"camera_map: a camera is renamed twice ({dict(self.camera_map)})")

    @property
    def selects(self) -> bool:
        """Whether `select` leaves episodes out (readers call it only then)."""
        return self.episodes is not None or self.tasks is not None or self.exclude_tasks is not None

    @property
    def ee_candidates(self) -> tuple[str, ...]:
        """The end-effector keys to try, in order."""
        return DEFAULT_EE_POS_KEYS if self.ee_pos_keys is None else self.ee_pos_keys

    @property
    def state_fallback(self) -> bool:
        """Whether a state's first three entries may stand in for a missing ee_pos key."""
        return self.ee_pos_keys is None

    def select(self, keys: Sequence[Any], tasks: Sequence[Sequence[str]], where: str) -> list[int]:
        """Positions of the episodes `episodes` and `tasks` keep, in order.

        `keys[i]` is episode i's number as `episodes` names it; `tasks[i]` the strings
        (instruction, task name) a `tasks` entry may match. A number or task the data
        lacks is an error naming what exists.
        """
        keep = list(range(len(keys)))
        if self.episodes is not None:
            pos = {int(k): i for i, k in enumerate(keys)}
            absent = [e for e in self.episodes if e not in pos]
            if absent:
                raise UserError(
                    f"{where}: episode(s) {format_ranges(absent)} not in the data "
                    f"(it has {format_ranges(sorted(pos))})"
                )
            wanted = set(self.episodes)
            keep = [i for i in keep if int(keys[i]) in wanted]
        have = {t for names in tasks for t in names if t}
        for chosen in (self.tasks, self.exclude_tasks):
            absent_t = [t for t in chosen or () if t not in have]
            if absent_t:
                shown = sorted(have)
                raise UserError(
                    f"{where}: task(s) {', '.join(map(repr, absent_t))} not in the data "
                    f"(it has {len(shown)}: {', '.join(map(repr, shown[:5]))}"
                    f"{', ...' if len(shown) > 5 else ''})"
                )
        if self.tasks is not None:
            wanted_t = set(self.tasks)
            keep = [i for i in keep if wanted_t.intersection(tasks[i])]
        if self.exclude_tasks is not None:
            dropped = set(self.exclude_tasks)
            keep = [i for i in keep if not dropped.intersection(tasks[i])]
        if not keep:
            raise UserError(f"{where}: the episodes and tasks selected leave no episode")
        return keep

    def wants_camera(self, name: str) -> bool:
        return self.cameras is None or name in self.cameras

    def missing_cameras(self, have: Sequence[str], where: str) -> None:
        """Raise when a requested camera, or a camera `camera_map` renames, is absent, or a
        new name is taken by another camera, listing the cameras that exist. Every reader
        calls it with all the cameras of the data."""
        listed = f"(cameras: {', '.join(sorted(have)) or 'none'})"
        missing = [c for c in self.cameras or () if c not in have]
        if missing:
            raise UserError(f"{where}: camera(s) {', '.join(missing)} not found {listed}")
        for new, old in self.camera_map:
            if old not in have:
                raise UserError(
                    f"{where}: camera_map: {new} = {old!r}: the data has no camera {old!r} {listed}"
                )
            renamed = {o for _, o in self.camera_map}
            if new in have and new not in renamed and self.wants_camera(new):
                raise UserError(
                    f"{where}: camera_map: {new} = {old!r}: the data already has "
                    f"a camera {new!r} {listed}; rename it too, or leave it out "
                    "with cameras"
                )

    def overrides(self) -> dict[str, Any]:
        """The fields that differ from the defaults, as `open_dataset(path, **overrides)`
        keywords (JSON-able: a stage key can hash them; defaults add nothing to it)."""
        default = ReaderOptions()
        return {
            f.name: list(v) if isinstance(v, tuple) else v
            for f in dataclasses.fields(self)
            if (v := getattr(self, f.name)) != getattr(default, f.name)
        }

    @classmethod
    def from_settings(
        cls,
        *,
        cameras: Sequence[str] | None = None,
        image_orientation: str = "as-stored",
        ee_pos_keys: Sequence[str] | None = None,
        state_keys: Sequence[str] | None = None,
        action_keys: Sequence[str] | None = None,
        instruction_keys: Sequence[str] | None = None,
        split: str | None = None,
        episodes: str | Sequence[int] | None = None,
        tasks: Sequence[str] | None = None,
        skip_missing: bool = False,
        no_cameras: bool = False,
        exclude_tasks: Sequence[str] | None = None,
        data_path_template: str | None = None,
        video_path_template: str | None = None,
    ) -> ReaderOptions:
        """Options from CLI flags or a config's `[data]` table: an empty or missing value
        keeps the default. `episodes` may be a string of indices and ranges ("0-9,12");
        `no_cameras` loads no camera (it excludes naming cameras)."""
        kw: dict[str, Any] = {
            "image_orientation": image_orientation or "as-stored",
            "split": split or None,
            "skip_missing": bool(skip_missing),
            "data_path_template": data_path_template or None,
            "video_path_template": video_path_template or None,
        }
        if no_cameras and cameras:
            raise UserError("--no-cameras and --camera exclude each other")
        if no_cameras:
            kw["cameras"] = ()
        if isinstance(episodes, str):
            kw["episodes"] = parse_ranges(episodes) if episodes.strip() else None
        elif episodes is not None and len(episodes):
            kw["episodes"] = tuple(int(e) for e in episodes)
        for name, chosen in (("tasks", tasks), ("exclude_tasks", exclude_tasks)):
            if chosen:
                kw[name] = (chosen,) if isinstance(chosen, str) else tuple(chosen)
        for name, value in (
            ("cameras", cameras),
            ("ee_pos_keys", ee_pos_keys),
            ("state_keys", state_keys),
            ("action_keys", action_keys),
            ("instruction_keys", instruction_keys),
        ):
            if value:
                kw[name] = (value,) if isinstance(value, str) else tuple(value)
        return cls(**kw)


def parse_ranges(text: str) -> tuple[int, ...]:
    """ "0-9,12" -> (0, 1, ..., 9, 12): indices and inclusive ranges, in the order given,
    each once."""
    out: dict[int, None] = {}
    for part in text.split(","):
        part = part.strip()
        lo, sep, hi = part.partition("-")
        try:
            a = int(lo)
            b = int(hi) if sep else a
        except ValueError:
            raise UserError(
                f"--episodes: {part!r} is not an index or a range like 0-9 (in {text!r})"
            ) from None
        if a < 0 or b < a or b - a > MAX_RANGE:
            raise UserError(
                f"--episodes: {part!r} is not a range of indices >= 0 "
                f"(at most {MAX_RANGE + 1} in one range)"
            )
        out.update(dict.fromkeys(range(a, b + 1)))
    return tuple(out)


def format_ranges(values: Sequence[int]) -> str:
    """(0, 1, 2, 5) -> "0-2, 5" (sorted)."""
    vals = sorted(set(int(v) for v in values))
    parts: list[str] = []
    i = 0
    while i < len(vals):
        j = i
        while j + 1 < len(vals) and vals[j + 1] == vals[j] + 1:
            j += 1
        parts.append(str(vals[i]) if i == j else f"{vals[i]}-{vals[j]}")
        i = j + 1
    return ", ".join(parts) or "none"


def reader_options_for(data: Any) -> ReaderOptions:
    """The reader options of a config's `[data]` table (`collage.experiment.config.FilesDataConfig`
    or anything with its field names): cameras, image_orientation, ee_pos_keys,
    state_keys, action_keys, instruction_keys, split."""
    return ReaderOptions.from_settings(
        **{
            name: getattr(data, name, None)
            for name in (
                "cameras",
                "image_orientation",
                "ee_pos_keys",
                "state_keys",
                "action_keys",
                "instruction_keys",
                "split",
            )
        }
    )


def orient(frames: np.ndarray, orientation: str, *, single: bool) -> np.ndarray:
    """Apply `orientation` to frames [..., H, W(, C)]; `single` means no leading T axis."""
    if orientation == "as-stored":
        return frames
    h_axis = 0 if single else 1
    if orientation == "flip-vertical":
        return np.ascontiguousarray(np.flip(frames, axis=h_axis))
    return np.ascontiguousarray(np.flip(frames, axis=(h_axis, h_axis + 1)))


def orient_intrinsics(k: np.ndarray, orientation: str, height: int, width: int) -> np.ndarray:
    """Pinhole intrinsics [3, 3] of frames [height, width] after `orient(..., orientation)`.

    A flip mirrors pixel coordinates (v -> H-1-v, and u -> W-1-u for a rotation), so the
    focal lengths change sign with the axes they mirror; back-projected points are then
    the same whichever orientation the frames are read in.
    """
    k = np.asarray(k, dtype=np.float64)
    if orientation == "as-stored":
        return k
    flip = np.eye(3)
    flip[1, 1], flip[1, 2] = -1.0, height - 1.0
    if orientation == "rotate-180":
        flip[0, 0], flip[0, 2] = -1.0, width - 1.0
    return flip @ k
