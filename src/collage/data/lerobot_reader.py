"""Read LeRobotDataset folders, codebase v2.0/v2.1 and v3.0 (parquet + mp4).

v2.x: one parquet per episode, `data/chunk-XXX/episode_XXXXXX.parquet`, one mp4 per
episode and camera, `meta/episodes.jsonl` (index, tasks, length), `meta/tasks.jsonl`.
v3.0: many episodes per file, `data/chunk-XXX/file-XXX.parquet` and
`videos/<key>/chunk-XXX/file-XXX.mp4`; `meta/episodes/**/*.parquet` gives each episode's
data file, row range and per-camera video file with from/to timestamps;
`meta/tasks.parquet` maps task strings to indices. Path templates come from info.json.

Opening reads only the metadata files; numeric columns load per episode (one cached
table per data file), video frames decode only when indexed.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from collage.data import lfs
from collage.data.bounds import check_frame, check_step_shape
from collage.data.checks import check_finite
from collage.data.episode import Camera, Dataset, Episode, Index, LazyArray, Provenance
from collage.data.fingerprint import StoredBytes
from collage.data.lazy import (
    EpisodeInfo,
    HandleCache,
    LazyEpisodes,
    ee_pos_meta,
    normalize_index,
    warn_once,
)
from collage.data.lerobot_paths import Template, found_elsewhere
from collage.data.options import ReaderOptions, format_ranges, orient
from collage.data.video import decode_frames
from collage.errors import UserError

log = logging.getLogger(__name__)

V2_DATA = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
V2_VIDEO = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
V3_DATA = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
V3_VIDEO = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
V2_FIELDS = frozenset({"episode_chunk", "episode_index"})
V3_FIELDS = frozenset({"chunk_index", "file_index"})
BOOKKEEPING = frozenset({"timestamp", "frame_index", "episode_index", "index", "task_index"})
REWARD_KEYS = ("next.reward", "reward")
DONE_KEYS = ("next.done", "done")
NUMERIC = frozenset(
    {
        "float16",
        "float32",
        "float64",
        "int8",
        "int16",
        "int32",
        "int64",
        "uint8",
        "uint16",
        "uint32",
        "bool",
    }
)


@dataclass(frozen=True)
class _VideoRef:
    camera: str
    path: str
    from_ts: float
    missing: bool = False  # listed in info.json, but the file does not exist


@dataclass(frozen=True)
class _LeRecord:
    episode: int
    length: int
    instruction: str
    data_file: str
    row_range: tuple[int, int] | None  # global `index` range [from, to) in a v3 file
    videos: tuple[_VideoRef, ...]
    images: tuple[tuple[str, str], ...]  # (camera, parquet column) stored as image bytes


@dataclass(frozen=True)
class _Layout:
    root: Path
    version: str
    fps: float
    action: str
    ee: str
    ee_is_state: bool
    low_dim: tuple[str, ...]
    cameras: dict[str, tuple[str, tuple[int, int, int], str]]  # name -> (key, HWC, dtype)
    shapes: dict[str, tuple[int, ...]]  # numeric feature key -> per-step shape (info.json)
    reward: str | None = None
    done: str | None = None
    action_names: tuple[str, ...] | None = None  # info.json's names of the action dimensions
    templates: tuple[Template, ...] = field(default=(), compare=False)  # data, video paths


def _names(feature: dict[str, Any]) -> tuple[str, ...] | None:
    """A feature's dimension names: a list, or a dict holding one list (LeRobot writes
    both); None when absent or of another form."""
    names = feature.get("names")
    if isinstance(names, dict) and len(names) == 1:
        names = next(iter(names.values()))
    if isinstance(names, list) and all(isinstance(n, str) for n in names):
        return tuple(names)
    return None


def _low_dim_name(key: str) -> str:
    return key.removeprefix("observation.")


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise UserError(f"{path}: missing (needed by the LeRobot layout)") from None
    except (OSError, json.JSONDecodeError) as err:
        raise UserError(f"{path}: not valid JSON: {err}") from None


def _read_jsonl(path: Path) -> list[dict[str, Any]]:
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError:
        raise UserError(f"{path}: missing (needed by the LeRobot layout)") from None
    out = []
    for n, line in enumerate(lines, 1):
        if line.strip():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError as err:
                raise UserError(f"{path}: line {n} is not valid JSON: {err}") from None
    return out


def _read_parquet(path: Path, columns: list[str] | None = None, **kw: Any) -> pa.Table:
    try:
        return pq.read_table(path, columns=columns, **kw)
    except FileNotFoundError:
        raise UserError(f"{path}: missing (needed by the LeRobot layout)") from None
    except (pa.ArrowException, OSError) as err:
        raise UserError(f"{path}: not a readable parquet file (corrupt?): {err}") from None


def _shape(key: str, feature: dict[str, Any], where: str) -> tuple[int, ...]:
    """A feature's declared per-step shape: non-negative integers, within MAX_STEP_VALUES."""
    dims = feature.get("shape", [])
    if not isinstance(dims, list | tuple) or not all(
        isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in dims
    ):
        raise UserError(f"{where}: feature {key} has shape {dims!r}, not a list of sizes")
    shape = tuple(dims)
    if feature.get("dtype") not in ("video", "image"):
        check_step_shape(shape, where, key)
    return shape


def _camera_shape(key: str, feature: dict[str, Any], where: str) -> tuple[int, int, int]:
    info = feature.get("info") or {}
    names = [str(n).lower() for n in (feature.get("names") or [])]
    if isinstance(info, dict) and "video.height" in info and "video.width" in info:
        hwc: tuple[Any, ...] = (info["video.height"], info["video.width"], 3)
    else:
        shape = _shape(key, feature, where)
        if len(shape) != 3:
            raise UserError(f"{where}: camera feature {key} has no usable shape: {list(shape)}")
        chw = names[:1] in (["channel"], ["channels"], ["c"]) or shape[0] == 3
        hwc = (shape[1], shape[2], shape[0]) if chw else shape
    check_frame(hwc, where, key)
    return hwc[0], hwc[1], hwc[2]


def _fps(info: dict[str, Any], where: str) -> float:
    value = info.get("fps")
    fps = value if isinstance(value, int | float) and not isinstance(value, bool) else math.nan
    if not math.isfinite(fps) or fps <= 0:
        raise UserError(f"{where}: 'fps' is {value!r}, not a positive number of frames per second")
    return float(fps)


def _layout(root: Path, info: dict[str, Any], options: ReaderOptions) -> _Layout:
    where = str(root / "meta" / "info.json")
    version = str(info.get("codebase_version", ""))
    if not version:
        raise UserError(
            f"{where}: not a LeRobot dataset (its meta/info.json has no codebase_version)"
        )
    if not (version.startswith("v2") or version.startswith("v3")):
        raise UserError(
            f"{where}: unsupported LeRobot codebase_version {version!r} "
            "(supported: v2.0, v2.1, v3.0)"
        )
    features: dict[str, dict[str, Any]] = info.get("features") or {}
    if not features:
        raise UserError(f"{where}: no 'features'")
    if not isinstance(features, dict) or not all(isinstance(f, dict) for f in features.values()):
        raise UserError(f"{where}: 'features' is not an object of feature objects")
    fps = _fps(info, where)
    action = next((k for k in options.action_keys if k in features), None)
    if action is None:
        raise UserError(
            f"{where}: missing required key: none of {', '.join(options.action_keys)} in features"
        )
    if str(features[action].get("dtype", "")) not in NUMERIC:
        raise UserError(
            f"{where}: the action feature {action} has dtype "
            f"{features[action].get('dtype')!r}, not a number type"
        )

    def numeric_key(name: str) -> str | None:
        # `observation.<name>` as specified, or a top-level `<name>` as some projects publish.
        for key in (f"observation.{name}", name):
            feat = features.get(key)
            if (
                feat is not None
                and str(feat.get("dtype", "")) in NUMERIC
                and key not in BOOKKEEPING
                and key != action
            ):
                return key
        return None

    ee = next((k for n in options.ee_candidates if (k := numeric_key(n))), None)
    ee_is_state = False
    if ee is None and options.state_fallback:
        ee = next((k for n in options.state_keys if (k := numeric_key(n))), None)
        ee_is_state = ee is not None
    if ee is None:
        keys = (*options.ee_candidates, *(options.state_keys if options.state_fallback else ()))
        numeric = sorted(
            k
            for k, f in features.items()
            if str(f.get("dtype", "")) in NUMERIC and k not in BOOKKEEPING
        )
        raise UserError(
            f"{where}: missing required key: none of {', '.join(keys)} (as observation.<key> "
            "or a top-level key) for the end-effector position; name it with --ee-pos-key "
            f"(numeric features: {', '.join(numeric) or 'none'})"
        )
    cameras = {}
    low_dim = []
    for key, feat in sorted(features.items()):
        dtype = str(feat.get("dtype", ""))
        if dtype in ("video", "image"):
            name = key.removeprefix("observation.images.").removeprefix("observation.")
            cameras[name] = (key, _camera_shape(key, feat, where), dtype)
        elif key.startswith("observation.") and dtype in NUMERIC and (key != ee or ee_is_state):
            low_dim.append(key)
    if ee_is_state and not ee.startswith("observation."):
        low_dim.append(ee)  # a top-level state is still a state
    options.missing_cameras(sorted(cameras), where)
    cameras = {n: c for n, c in cameras.items() if options.wants_camera(n)}
    shapes = {k: _shape(k, f, where) for k, f in features.items() if str(f.get("dtype")) in NUMERIC}
    reward = next((k for k in REWARD_KEYS if k in features), None)
    done = next((k for k in DONE_KEYS if k in features), None)
    return _Layout(
        root,
        version,
        fps,
        action,
        ee,
        ee_is_state,
        tuple(sorted(low_dim)),
        cameras,
        shapes,
        reward,
        done,
        _names(features[action]),
        _path_templates(root, info, version, options),
    )


def _first_task(tasks: Any) -> str:
    if isinstance(tasks, list | tuple | np.ndarray):
        return str(tasks[0]) if len(tasks) else ""
    return "" if tasks is None else str(tasks)


def _path_templates(
    root: Path, info: dict[str, Any], version: str, options: ReaderOptions
) -> tuple[Template, Template]:
    """The data and video templates: a reader option, else info.json's, else the
    version's default; each checked for unknown fields before any path is built."""
    v3 = version.startswith("v3")
    fields = V3_FIELDS if v3 else V2_FIELDS
    where = str(root / "meta" / "info.json")
    out = []
    for name, option, default in (
        ("data_path", options.data_path_template, V3_DATA if v3 else V2_DATA),
        ("video_path", options.video_path_template, V3_VIDEO if v3 else V2_VIDEO),
    ):
        own = where if option is None else f"{name}_template (reader option)"
        text = option if option is not None else (info.get(name) or default)
        extra = {"video_key"} if name == "video_path" else set()
        out.append(Template(name, text, own, root, fields | extra))
    return out[0], out[1]


def _as_int(value: Any, what: str) -> int:
    """An integer from metadata (an integral float too: pandas writes some as floats)."""
    if isinstance(value, float) and value.is_integer():
        return int(value)
    if not isinstance(value, int) or isinstance(value, bool):
        raise UserError(f"{what} is {value!r}, not an integer")
    return value


def _int_field(entry: dict[str, Any], key: str, where: str, default: int | None = None) -> int:
    return _as_int(entry.get(key, default), f"{where}: {key}")


def _index_v2(root: Path, info: dict[str, Any], layout: _Layout) -> list[_LeRecord]:
    path = root / "meta" / "episodes.jsonl"
    episodes = _read_jsonl(path)
    chunks = info.get("chunks_size") or 1000
    if not isinstance(chunks, int) or isinstance(chunks, bool) or chunks <= 0:
        raise UserError(f"{root / 'meta' / 'info.json'}: chunks_size {chunks!r} is not > 0")
    data_tpl, video_tpl = layout.templates
    for n, ep in enumerate(episodes, 1):
        if not isinstance(ep, dict):
            raise UserError(f"{path}: line {n} is not an object")
        _int_field(ep, "episode_index", f"{path}: line {n}")
        _int_field(ep, "length", f"{path}: line {n}", -1)
    records = []
    for ep in sorted(episodes, key=lambda e: int(e["episode_index"])):
        idx = int(ep["episode_index"])
        fmt = {"episode_chunk": idx // chunks, "episode_index": idx}
        instruction = _first_task(ep.get("tasks"))
        videos = tuple(
            _video_ref(name, video_tpl.fill(video_key=key, **fmt), 0.0)
            for name, (key, _, dtype) in layout.cameras.items()
            if dtype == "video"
        )
        records.append(
            _LeRecord(
                episode=idx,
                length=int(ep.get("length", -1)),
                instruction=instruction,
                data_file=str(data_tpl.fill(**fmt)),
                row_range=None,
                videos=videos,
                images=tuple((n, k) for n, (k, _, d) in layout.cameras.items() if d == "image"),
            )
        )
    return records


def _video_ref(camera: str, path: Path, from_ts: float) -> _VideoRef:
    return _VideoRef(camera, str(path), from_ts, missing=not lfs.has_data(path))


def _index_v3(root: Path, info: dict[str, Any], layout: _Layout) -> list[_LeRecord]:
    files = sorted((root / "meta" / "episodes").rglob("*.parquet"))
    if not files:
        raise UserError(f"{root / 'meta' / 'episodes'}: no episode metadata parquet files")
    data_tpl, video_tpl = layout.templates
    rows: list[dict[str, Any]] = []
    for f in files:  # an empty, truncated or garbage file is one line naming it
        wanted = [c for c in _schema_names(f) if not c.startswith("stats/")]
        part = _read_parquet(f, wanted).to_pylist()
        if part and not all(isinstance(r.get("episode_index"), int) for r in part):
            raise UserError(f"{f}: episode metadata without an integer episode_index column")
        rows.extend(part)
    records = []
    for ep in sorted(rows, key=lambda e: int(e["episode_index"])):
        idx = int(ep["episode_index"])
        where = f"{root}: episode {idx}"
        for key in ("data/chunk_index", "data/file_index", "dataset_from_index"):
            if key not in ep:
                raise UserError(f"{where}: episode metadata lacks {key!r}")
        data_file = data_tpl.fill(
            chunk_index=_int_field(ep, "data/chunk_index", where),
            file_index=_int_field(ep, "data/file_index", where),
        )
        row_range = (
            _int_field(ep, "dataset_from_index", where),
            _int_field(ep, "dataset_to_index", where),
        )
        length = _int_field(ep, "length", where, row_range[1] - row_range[0])
        if length != row_range[1] - row_range[0]:
            raise UserError(
                f"{where}: episode metadata says length {length} but rows {row_range[0]} to "
                f"{row_range[1]} (dataset_from_index, dataset_to_index) are "
                f"{row_range[1] - row_range[0]}"
            )
        videos = []
        for name, (key, _, dtype) in layout.cameras.items():
            if dtype != "video":
                continue
            try:
                chunk, file = ep[f"videos/{key}/chunk_index"], ep[f"videos/{key}/file_index"]
                from_ts = float(ep[f"videos/{key}/from_timestamp"])
                to_ts = float(ep[f"videos/{key}/to_timestamp"])
            except KeyError as err:
                raise UserError(f"{where}: episode metadata lacks {err}") from None
            except (TypeError, ValueError) as err:
                raise UserError(
                    f"{where}: video {key}: a timestamp is not a number: {err}"
                ) from None
            path = video_tpl.fill(
                video_key=key,
                chunk_index=_as_int(chunk, f"{where}: videos/{key}/chunk_index"),
                file_index=_as_int(file, f"{where}: videos/{key}/file_index"),
            )
            n_frames = round((to_ts - from_ts) * layout.fps)
            if abs(n_frames - length) == 1:
                # Published v3 datasets are often one frame off at an episode's end; the
                # frames are indexed from from_timestamp, so the data rows decide the count.
                warn_once(
                    f"{root}:{key}:slack",
                    (
                        f"{where}: video {key}: from_timestamp {from_ts:.4f} s to to_timestamp "
                        f"{to_ts:.4f} s spans {n_frames} frames at {layout.fps:g} fps, the data "
                        f"has {length} rows; reading {length} frames from from_timestamp (one "
                        "frame of slack allowed; later episodes are not reported)"
                    ),
                )
            elif n_frames != length:
                raise UserError(
                    f"{where}: video {key}: from_timestamp {from_ts:.4f} s to to_timestamp "
                    f"{to_ts:.4f} s spans {n_frames} frames at {layout.fps:g} fps, but the "
                    f"data has {length} rows for this episode (meta/episodes and the data "
                    "disagree by more than one frame)"
                )
            videos.append(_video_ref(name, path, from_ts))
        records.append(
            _LeRecord(
                episode=idx,
                length=length,
                instruction=_first_task(ep.get("tasks")),
                data_file=str(data_file),
                row_range=row_range,
                videos=tuple(videos),
                images=tuple((n, k) for n, (k, _, d) in layout.cameras.items() if d == "image"),
            )
        )
    return records


def load_task_names(root: Path) -> dict[int, str]:
    """task_index -> task string, from meta/tasks.jsonl (v2) or meta/tasks.parquet (v3)."""
    jsonl, parquet = root / "meta" / "tasks.jsonl", root / "meta" / "tasks.parquet"
    if jsonl.exists():
        return {int(t["task_index"]): str(t["task"]) for t in _read_jsonl(jsonl)}
    if not parquet.exists():
        return {}
    table = _read_parquet(parquet)
    # pandas writes the task strings as the index: a column named "task" or "__index_level_0__"
    text = next(
        (
            c
            for c in table.column_names
            if c != "task_index" and pa.types.is_string(table.schema.field(c).type)
        ),
        None,
    )
    if text is None or "task_index" not in table.column_names:
        return {}
    return dict(
        zip(table.column("task_index").to_pylist(), table.column(text).to_pylist(), strict=True)
    )


def _is_list(typ: pa.DataType) -> bool:
    return pa.types.is_list(typ) or pa.types.is_fixed_size_list(typ) or pa.types.is_large_list(typ)


def _column(table: pa.Table, name: str, file: str) -> np.ndarray:
    """A list (nested lists too) or scalar column as a 2-D array [rows, values], in its
    stored dtype; rows of unequal lengths, empty cells or values that are not numbers
    are one line naming the file and the column."""
    col = table.column(name).combine_chunks()
    n = len(col)
    per_row = 1
    while _is_list(col.type):
        if col.null_count:
            raise UserError(f"{file}: column {name} has empty (null) cells")
        lengths = pc.list_value_length(col).to_numpy(zero_copy_only=False)
        if lengths.size and (lengths != lengths[0]).any():
            row = int(np.argmax(lengths != lengths[0]))
            raise UserError(
                f"{file}: column {name} has ragged rows (row 0 holds {lengths[0]} values, "
                f"row {row} {lengths[row]})"
            )
        per_row *= int(lengths[0]) if lengths.size else 0
        col = col.flatten()
    typ = col.type
    if not (pa.types.is_integer(typ) or pa.types.is_floating(typ) or pa.types.is_boolean(typ)):
        raise UserError(f"{file}: column {name} holds {typ} values, not numbers")
    if col.null_count:
        raise UserError(f"{file}: column {name} has empty (null) cells")
    return col.to_numpy(zero_copy_only=False).reshape(n, per_row)


def _same_episode(table: pa.Table, rec: _LeRecord) -> None:
    """Refuse rows whose own episode_index is not the episode's: a row range (v3.0) or a
    file (v2.x) shifted onto another episode would otherwise be read as this one."""
    if "episode_index" not in table.column_names or not table.num_rows:
        return
    found = np.unique(table.column("episode_index").to_numpy())
    if found.size == 1 and int(found[0]) == rec.episode:
        return
    what = (
        f"its rows {rec.row_range[0]}..{rec.row_range[1] - 1} in meta/episodes "
        "(dataset_from_index, dataset_to_index)"
        if rec.row_range is not None
        else "its data file"
    )
    raise UserError(
        f"{rec.data_file}: episode {rec.episode}: {what} hold rows of episode(s) "
        f"{format_ranges(found.tolist())} by their episode_index column; the episode "
        "metadata and the data disagree"
    )


def _drop(table: pa.Table) -> None:
    """Tables need no closing; the cache just forgets them."""


class _LeRobotSource:
    def __init__(self, layout: _Layout, options: ReaderOptions, tasks: dict[int, str]) -> None:
        self.layout = layout
        self.tasks = tasks
        self.options = options
        self.columns = list(
            dict.fromkeys(
                [
                    layout.action,
                    layout.ee,
                    *layout.low_dim,
                    *(k for k in (layout.reward, layout.done) if k),
                ]
            )
        )
        self.tables: HandleCache[pa.Table] = HandleCache(self._load_table, _drop, maxsize=4)

    def describe(self, rec: _LeRecord) -> EpisodeInfo:
        """What an episode holds, from the metadata alone (info.json shapes)."""
        lay = self.layout
        names = {n for n, _ in rec.images} | {v.camera for v in rec.videos}
        return EpisodeInfo(
            key=f"episode_{rec.episode:06d}",
            length=rec.length,
            task=rec.instruction,
            actions=lay.shapes[lay.action],
            ee_pos=(3,),
            low_dim={_low_dim_name(k): lay.shapes[k] for k in lay.low_dim},
            cameras={n: {"rgb": lay.cameras[n][1]} for n in sorted(names)},
            ee_pos_key=lay.ee,
            ee_from_state=lay.ee_is_state,
            missing_cameras=tuple(sorted(v.camera for v in rec.videos if v.missing)),
            extras=tuple(
                name for name, key in (("rewards", lay.reward), ("dones", lay.done)) if key
            ),
        )

    def _load_table(self, path: str) -> pa.Table:
        names = set(_schema_names(Path(path)))
        missing = [c for c in self.columns if c not in names]
        if missing:
            raise UserError(f"{path}: missing required column(s) {', '.join(missing)}")
        extra = ("index", "episode_index", "timestamp", "frame_index", "task_index")
        cols = self.columns + [c for c in extra if c in names]
        return _read_parquet(Path(path), sorted(set(cols), key=cols.index))

    def _rows(self, rec: _LeRecord) -> pa.Table:
        table = self.tables.get(rec.data_file)
        if rec.row_range is not None and "index" in table.column_names:
            index = table.column("index").to_numpy()
            mask = (index >= rec.row_range[0]) & (index < rec.row_range[1])
            table = table.filter(pa.array(mask))
            _same_episode(table, rec)
        elif rec.row_range is None and "episode_index" in table.column_names:
            _same_episode(table, rec)  # v2.x: the file is this episode's alone
        elif rec.row_range is not None:
            ep = table.column("episode_index").to_numpy()
            table = table.filter(pa.array(ep == rec.episode))
        return table

    def _video(
        self, rec: _LeRecord, ref: _VideoRef, timestamps: np.ndarray, shape: tuple[int, int, int]
    ) -> LazyArray:
        orientation = self.options.image_orientation
        fps = self.layout.fps
        key = self.layout.cameras[ref.camera][0]

        def load(index: Index) -> np.ndarray:
            if ref.missing or not lfs.has_data(ref.path):
                what = lfs.HINT if lfs.is_pointer(ref.path) else "video file missing"
                raise UserError(
                    f"{ref.path}: {what} (camera {ref.camera}, feature {key} in "
                    "meta/info.json); choose other cameras with --camera, or skip_missing"
                )
            selector, inverse, single = normalize_index(index, rec.length)
            ts = np.atleast_1d(timestamps[selector])
            if ts.size == 0:
                return np.zeros((0, *shape), np.uint8)
            frames = decode_frames(ref.path, (ts + ref.from_ts).tolist(), fps)
            if inverse is not None:
                frames = frames[inverse]
            out = frames[0] if single else frames
            return orient(out, orientation, single=single)

        ts_id = hashlib.blake2b(np.ascontiguousarray(timestamps).tobytes(), digest_size=8)
        stored = StoredBytes(
            "file",
            ref.path,
            ident=key,
            params=(f"from={ref.from_ts!r}|ts={ts_id.hexdigest()}|orientation={orientation}"),
        )
        return LazyArray((rec.length, *shape), np.uint8, load, stored=stored)

    def _images(self, rec: _LeRecord, column: str, shape: tuple[int, int, int]) -> LazyArray:
        orientation = self.options.image_orientation

        def load(index: Index) -> np.ndarray:
            import cv2

            selector, inverse, single = normalize_index(index, rec.length)
            table = _read_parquet(Path(rec.data_file), [column, "index", "episode_index"])
            if rec.row_range is not None:
                idx = table.column("index").to_numpy()
                table = table.filter(pa.array((idx >= rec.row_range[0]) & (idx < rec.row_range[1])))
            cells = table.column(column).to_pylist()
            picked = [cells[i] for i in np.atleast_1d(np.arange(rec.length)[selector])]
            frames = []
            for cell in picked:
                raw = cell.get("bytes") if isinstance(cell, dict) else cell
                img = cv2.imdecode(np.frombuffer(raw or b"", np.uint8), cv2.IMREAD_COLOR)
                if img is None:
                    raise UserError(f"{rec.data_file}: cannot decode image in column {column}")
                frames.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
            arr = np.stack(frames) if frames else np.zeros((0, *shape), np.uint8)
            if inverse is not None:
                arr = arr[inverse]
            return orient(arr[0] if single else arr, orientation, single=single)

        # The image bytes live in the data file: its bytes (all of them) stand for them.
        stored = StoredBytes(
            "file",
            rec.data_file,
            ident=column,
            params=(f"episode={rec.episode}|rows={rec.row_range}|orientation={orientation}"),
        )
        return LazyArray((rec.length, *shape), np.uint8, load, stored=stored)

    def build(self, rec: _LeRecord) -> Episode:
        table = self._rows(rec)
        n = table.num_rows
        if n != rec.length:
            raise UserError(
                f"{rec.data_file}: episode {rec.episode} has {n} rows but its metadata says "
                f"{rec.length} steps (actions and observations differ in length)"
            )
        key = f"episode_{rec.episode:06d}"

        def numeric(name: str) -> np.ndarray:
            arr = _column(table, name, rec.data_file)
            declared = self.layout.shapes.get(name)
            if declared is not None and arr.shape[1] != math.prod(declared):
                raise UserError(
                    f"{rec.data_file}: column {name} holds {arr.shape[1]} values per row, "
                    f"meta/info.json declares shape {list(declared)}"
                )
            check_finite(arr, file=rec.data_file, episode=key, key=name)
            return arr.astype(np.float32)

        actions = numeric(self.layout.action)
        ee = numeric(self.layout.ee)
        if ee.shape[1] < 3:
            raise UserError(f"{rec.data_file}: {self.layout.ee} has {ee.shape[1]} dims, need 3")
        low_dim = {_low_dim_name(k): numeric(k) for k in self.layout.low_dim}
        rewards = numeric(self.layout.reward).reshape(-1) if self.layout.reward else None
        dones = (
            (_column(table, self.layout.done, rec.data_file).reshape(-1) != 0).astype(np.uint8)
            if self.layout.done
            else None
        )
        if "timestamp" in table.column_names:
            ts = table.column("timestamp").to_numpy().astype(np.float64)
        elif "frame_index" in table.column_names:
            ts = table.column("frame_index").to_numpy() / self.layout.fps
        else:
            ts = np.arange(n) / self.layout.fps
        if n and abs(ts[0]) > 1e-9:
            # Some datasets count from one frame period: index frames relative to the
            # episode's first timestamp, so frame i is the episode's i-th video frame.
            warn_once(
                f"{self.layout.root}:ts0",
                (
                    f"{rec.data_file}: episode {rec.episode}'s timestamps start at {ts[0]:.4f} s, "
                    "not 0; video frames are read relative to each episode's first timestamp"
                ),
            )
            ts = ts - ts[0]
        cameras: dict[str, Camera] = {}
        for ref in rec.videos:
            shape = self.layout.cameras[ref.camera][1]
            cameras[ref.camera] = Camera(rgb=self._video(rec, ref, ts, shape))
        for name, column in rec.images:
            cameras[name] = Camera(rgb=self._images(rec, column, self.layout.cameras[name][1]))
        instruction = rec.instruction
        if not instruction and "task_index" in table.column_names and n:
            instruction = self.tasks.get(int(table.column("task_index")[0].as_py()), "")
        return Episode(
            key=key,
            instruction=instruction,
            actions=actions,
            ee_pos=np.ascontiguousarray(ee[:, :3]),
            low_dim=low_dim,
            cameras=dict(sorted(cameras.items())),
            provenance=Provenance(source=str(self.layout.root), episode_key=key, task=instruction),
            attrs={"episode_index": rec.episode},
            rewards=rewards,
            dones=dones,
        )


def _schema_names(path: Path) -> list[str]:
    try:
        return pq.read_schema(path).names
    except FileNotFoundError:
        raise UserError(f"{path}: missing (needed by the LeRobot layout)") from None
    except (pa.ArrowException, OSError) as err:
        raise UserError(f"{path}: not a readable parquet file (corrupt?): {err}") from None


def _missing_files(rec: _LeRecord, present: dict[str, bool]) -> list[str]:
    """The files an episode needs that do not exist (its data file, its videos);
    `present` memoises data files (v3 episodes share them)."""
    if rec.data_file not in present:
        present[rec.data_file] = lfs.has_data(rec.data_file)
    out = [] if present[rec.data_file] else [rec.data_file]
    return out + [v.path for v in rec.videos if v.missing]


def _task_index_of(rec: _LeRecord, tasks: dict[int, str]) -> str:
    """An episode's task from its data rows' task_index (no per-episode task list)."""
    if not os.path.isfile(rec.data_file) or "task_index" not in _schema_names(Path(rec.data_file)):
        return ""
    table = _read_parquet(Path(rec.data_file), ["task_index", "episode_index"])
    ep = table.column("episode_index").to_numpy()
    idx = table.column("task_index").to_numpy()[ep == rec.episode]
    return tasks.get(int(idx[0]), "") if idx.size else ""


def _select(
    root: Path, records: list[_LeRecord], options: ReaderOptions, tasks: dict[int, str]
) -> tuple[list[_LeRecord], dict[str, list[str]], list[str]]:
    """Apply the episode and task selection, then find absent files (before any decoding); with
    skip_missing, leave those episodes out. Returns the records, the absent files of
    each episode still listed (skipped ones, with skip_missing) and the absent data files."""
    if options.selects:
        by_task = options.tasks is not None or options.exclude_tasks is not None
        names = [(r.instruction or (_task_index_of(r, tasks) if by_task else ""),) for r in records]
        keep = options.select([r.episode for r in records], names, str(root))
        records = [records[i] for i in keep]
    present: dict[str, bool] = {}
    missing = {f"episode_{r.episode:06d}": m for r in records if (m := _missing_files(r, present))}
    absent_data = sorted(f for f, ok in present.items() if not ok)
    if options.skip_missing and missing:
        kept = [r for r in records if f"episode_{r.episode:06d}" not in missing]
        if not kept:
            cams = sorted({v.camera for r in records for v in r.videos if v.missing})
            what = [
                f"cameras with absent videos: {', '.join(cams)} (--camera or --no-cameras "
                "reads without them)"
            ] * bool(cams)
            if absent_data:  # no camera choice reads these: they hold the actions
                what.append(f"{len(absent_data)} data file(s) absent")
            hint = _missing_hint(root, missing, absent_data)
            raise UserError(
                f"{root}: --skip-missing leaves no episode (files are absent for "
                f"all {len(records)}; {'; '.join(what)}"
                f"{f'; {hint}' if hint else ''})"
            )
        warn_once(
            f"{root}:skipped",
            (
                f"{root}: --skip-missing: left out {len(missing)} of {len(records)} episodes "
                f"whose files are absent: {', '.join(list(missing)[:10])}"
                f"{', ...' if len(missing) > 10 else ''}"
            ),
        )
        records = kept
    return records, missing, absent_data


def _missing_hint(root: Path, missing: dict[str, list[str]], absent_data: list[str]) -> str | None:
    """Where files of the absent files' names lie, when they do (the template is wrong),
    with the option that replaces that template."""
    data = set(absent_data)
    videos = [f for m in missing.values() for f in m if f not in data]
    hints = []
    for files, name in ((absent_data, "data_path"), (videos, "video_path")):
        if hint := found_elsewhere(root, dict.fromkeys(files)):
            flag = f"--{name.replace('_', '-')}-template"
            hints.append(f"{hint} (a wrong {name} template? {flag} replaces it)")
    return "; ".join(hints) or None


def open_lerobot(root: Path, options: ReaderOptions) -> Dataset:
    """Open a LeRobot v2.x or v3.0 dataset folder."""
    root = Path(os.path.abspath(root))
    info = _read_json(root / "meta" / "info.json")
    if not isinstance(info, dict):
        raise UserError(f"{root / 'meta' / 'info.json'}: expected a JSON object")
    layout = _layout(root, info, options)
    records = (_index_v3 if layout.version.startswith("v3") else _index_v2)(root, info, layout)
    if not records:
        raise UserError(f"{root}: no episodes in the episode metadata")
    for rec in records:
        if rec.length <= 0:
            raise UserError(f"{root}: episode {rec.episode} is empty (0 steps)")
    log.info("%s: LeRobot %s, %d episodes", root, layout.version, len(records))
    tasks = load_task_names(root)
    records, missing, absent_data = _select(root, records, options, tasks)
    if not options.skip_missing:
        for name in sorted({v.camera for r in records for v in r.videos if v.missing}):
            n = sum(any(v.camera == name and v.missing for v in r.videos) for r in records)
            warn_once(
                f"{root}:{name}:missing",
                (
                    f"{root}: camera {name} is listed in meta/info.json but its video files are "
                    f"missing for {n} of {len(records)} episodes; reading it will fail "
                    "(--skip-missing leaves those episodes out)"
                ),
            )
    if not tasks and all(not r.instruction for r in records):
        warn_once(
            str(root),
            f"{root}: no language instructions (no tasks in the episode "
            "metadata or the tasks file); every instruction is empty",
        )
    source = _LeRobotSource(layout, options, tasks)
    if any(not r.instruction for r in records) and tasks:
        # No per-episode task list: the task is only known from the data rows.
        episodes = LazyEpisodes(records, source.build)
        instruction_source = "task_index in the data rows (meta/tasks)"
    else:
        episodes = LazyEpisodes(records, source.build, source.describe)
        instruction_source = (
            "tasks in the episode metadata" if any(r.instruction for r in records) else "none"
        )
    return Dataset(
        episodes,
        path=str(root),
        format=f"lerobot-{layout.version}",
        meta={
            "fps": layout.fps,
            "fps_source": "meta/info.json",
            "action_key": layout.action,
            "action_names": list(layout.action_names) if layout.action_names else None,
            "codebase_version": layout.version,
            "index": episodes,
            # the robot, so a report can tell data of another embodiment apart
            "embodiment": rt if isinstance(rt := info.get("robot_type"), str) else "",
            "ee_pos": ee_pos_meta([(layout.ee, layout.ee_is_state)]),
            "missing_cameras": sorted({v.camera for r in records for v in r.videos if v.missing}),
            # absent files of the episodes read, and of those --skip-missing left out
            "missing_files": {} if options.skip_missing else missing,
            "skipped": missing if options.skip_missing else {},
            "missing_data_files": absent_data,  # no camera choice reads around these
            "missing_hint": _missing_hint(root, missing, absent_data) if missing else None,
            "path_templates": {
                "data": layout.templates[0].text,
                "video": layout.templates[1].text,
            },
            "instruction_source": [instruction_source],
        },
    )
