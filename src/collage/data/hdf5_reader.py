"""Read robomimic / LIBERO HDF5: one file, or a folder of files (LIBERO: one per task).

Opening reads only metadata (demo names, dataset shapes, a few attributes); actions and
low-dim observations load when an episode is accessed, pixels when frames are indexed.
Files are opened through a small LRU of handles, never thousands at once.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from collage.data import lfs
from collage.data.checks import check_finite
from collage.data.episode import Camera, Dataset, Episode, Index, LazyArray, Provenance
from collage.data.fingerprint import StoredBytes
from collage.data.frames import check_rgb_dtype, to_uint8
from collage.data.lazy import (
    EpisodeInfo,
    HandleCache,
    LazyEpisodes,
    ee_pos_meta,
    normalize_index,
    warn_once,
)
from collage.data.options import ReaderOptions, orient, orient_intrinsics
from collage.data.robomimic_writer import FILLED_ATTR, RESERVED_DEMO_ATTRS
from collage.errors import UserError

log = logging.getLogger(__name__)

HDF5_SUFFIXES = (".hdf5", ".h5", ".he5")
RGB_SUFFIXES = ("_image", "_rgb")
DEPTH_SUFFIXES = ("_depth",)
SEG_SUFFIXES = ("_mask", "_seg", "_segmentation")
# Demo attrs that are not small per-episode facts: robosuite's MJCF XML (tens of kB each).
SKIPPED_ATTRS = frozenset({"model_file", "key"})


@dataclass(frozen=True)
class _Stream:
    dataset: str  # path inside the file, e.g. data/demo_0/obs/agentview_image
    shape: tuple[int, ...]
    dtype: np.dtype
    gray: bool = (
        False  # RGB by its name, stored [T, H, W] or [T, H, W, 1]: read as 3 equal channels
    )


@dataclass(frozen=True)
class _CameraIndex:
    rgb: _Stream | None
    depth: _Stream | None
    seg: _Stream | None
    intrinsics: str | None
    extrinsics: str | None


@dataclass(frozen=True)
class _DemoRecord:
    file: str
    demo: str
    key: str
    length: int
    instruction: str
    task: str
    action_key: str
    action_dim: tuple[int, ...]
    ee_key: str
    ee_from_state: bool  # ee_pos is the first 3 entries of a state (no end-effector key)
    low_dim: tuple[tuple[str, tuple[int, ...]], ...]  # (name, per-step shape)
    cameras: tuple[tuple[str, _CameraIndex], ...]
    instruction_source: str  # "problem_info", "ep_meta", "env_args" or "file name"
    extras: tuple[str, ...] = ()  # rewards, dones: present in the demo
    states: bool = False  # the demo has simulator `states` [T, S]
    # Where ee_pos came from before a conversion (key, from_state), when the file says so
    ee_source: tuple[str, bool] | None = None

    @property
    def ee_meta(self) -> tuple[str, bool]:
        return self.ee_source or (f"obs/{self.ee_key}", self.ee_from_state)


def _demo_sort_key(name: str) -> tuple[int, str]:
    m = re.search(r"(\d+)$", name)
    return (int(m.group(1)) if m else -1, name)


def _decode(value: Any) -> Any:
    if isinstance(value, bytes):
        return value.decode("utf-8", errors="replace")
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    if isinstance(value, np.ndarray) and value.shape == ():
        return _decode(value[()])
    return value


def _json_attr(attrs: h5py.AttributeManager, name: str, where: str) -> dict[str, Any] | None:
    if name not in attrs:
        return None
    raw = _decode(attrs[name])
    try:
        value = json.loads(raw) if isinstance(raw, str) else None
    except json.JSONDecodeError:
        log.warning("%s: attribute %s is not valid JSON; ignored", where, name)
        return None
    return value if isinstance(value, dict) else None


def instruction_from_filename(path: str | Path) -> str:
    """LIBERO-style file name to words: underscores to spaces, `_demo` suffix dropped."""
    stem = Path(path).stem
    stem = re.sub(r"_demo$", "", stem)
    return stem.replace("_", " ").strip()


def _split_camera(name: str) -> tuple[str, str] | None:
    for kind, suffixes in (("rgb", RGB_SUFFIXES), ("depth", DEPTH_SUFFIXES), ("seg", SEG_SUFFIXES)):
        for suffix in suffixes:
            if name.endswith(suffix) and len(name) > len(suffix):
                return name[: -len(suffix)], kind
    return None


def _members(gid: h5py.h5g.GroupID) -> dict[str, Any]:
    """Name -> low-level object of a group's members (datasets as DatasetID).

    The low-level API avoids h5py's per-object Python wrappers: indexing a LIBERO-90
    folder touches ~40,000 datasets, and the wrappers would dominate the time.
    """
    out = {}
    for raw in gid:
        out[raw.decode("utf-8")] = h5py.h5o.open(gid, raw)
    return out


def _attr(gid: Any, name: str) -> Any | None:
    if not h5py.h5a.exists(gid, name.encode()):
        return None
    return _decode(h5py.AttributeManager(h5py.Group(gid))[name])


def read_env_args(path: Path, name: str = "env_args") -> dict[str, Any] | None:
    """robomimic's `data.attrs["env_args"]` (or the JSON attribute `name`) of one file,
    or None."""
    try:
        with h5py.File(path, "r") as f:
            return _json_attr(f["data"].attrs, name, str(path)) if "data" in f else None
    except OSError:
        return None


def _index_file(path: Path, options: ReaderOptions, key_prefix: str) -> list[_DemoRecord]:
    where = str(path)
    if lfs.is_pointer(path):
        raise UserError(f"{where}: {lfs.HINT}")
    try:
        f = h5py.File(path, "r")
    except OSError as err:
        raise UserError(
            f"{where}: not a readable HDF5 file (corrupt or truncated?): {err}"
        ) from None
    with f:
        try:
            return _index_open_file(f, where, options, key_prefix)
        except (OSError, KeyError, RuntimeError, ValueError) as err:
            raise UserError(f"{where}: cannot read HDF5 metadata (corrupt file?): {err}") from None


def _index_open_file(
    f: h5py.File, where: str, options: ReaderOptions, key_prefix: str
) -> list[_DemoRecord]:
    if "data" not in f or not isinstance(f["data"], h5py.Group):
        raise UserError(f"{where}: not a robomimic/LIBERO dataset (no 'data' group)")
    data = f["data"]
    problem = _json_attr(data.attrs, "problem_info", where) or {}
    file_instruction = problem.get("language_instruction")
    if isinstance(file_instruction, list):  # some LIBERO files store a one-element list
        file_instruction = " ".join(str(x) for x in file_instruction)
    env_name = (_json_attr(data.attrs, "env_args", where) or {}).get("env_name")
    env_name = env_name if isinstance(env_name, str) and env_name not in ("", "unknown") else None
    ee_source = _json_attr(data.attrs, "ee_pos_source", where) or {}
    # The end-effector key a conversion kept (a robomimic source's `robot0_eef_pos`)
    ee_named = _decode(data.attrs.get("ee_pos_key", "")) or None
    groups = {k: obj for k, obj in _members(data.id).items() if isinstance(obj, h5py.h5g.GroupID)}
    if not groups:
        raise UserError(f"{where}: no demos under 'data'")
    records = [
        _index_demo(
            groups[demo], demo, where, options, key_prefix, file_instruction, env_name, ee_named
        )
        for demo in sorted(groups, key=_demo_sort_key)
    ]
    if ee_source.get("from_state"):  # a conversion kept that ee_pos is a state's xyz
        keys = ", ".join(str(k) for k in ee_source.get("keys") or []) or "a state"
        records = [
            dataclasses.replace(r, ee_source=(keys, True)) if r.ee_key == "ee_pos" else r
            for r in records
        ]
    return records


def read_masks(path: Path) -> dict[str, list[str]]:
    """robomimic's filter keys of one file: `mask/<name>` -> demo names."""
    try:
        with h5py.File(path, "r") as f:
            group = f.get("mask")
            if not isinstance(group, h5py.Group):
                return {}
            return {
                name: [_decode(x) for x in ds[()].reshape(-1)]
                for name, ds in group.items()
                if isinstance(ds, h5py.Dataset)
            }
    except (OSError, KeyError, ValueError) as err:
        raise UserError(f"{path}: cannot read mask/ (corrupt file?): {err}") from None


def _member(gid: h5py.h5g.GroupID, name: str) -> Any | None:
    """One member of a group (low-level object), or None if absent."""
    raw = name.encode()
    return h5py.h5o.open(gid, raw) if gid.links.exists(raw) else None


def _index_demo(
    gid: h5py.h5g.GroupID,
    demo: str,
    where: str,
    options: ReaderOptions,
    key_prefix: str,
    file_instruction: Any,
    env_name: str | None = None,
    ee_named: str | None = None,
) -> _DemoRecord:
    dwhere = f"{where}: data/{demo}"
    # Only the members we use: LIBERO demos also hold robot_states, ...
    wanted = (*options.action_keys, "obs", "camera", "rewards", "dones", "states")
    members = {k: m for k in wanted if (m := _member(gid, k)) is not None}
    action_key, a_shape = _actions(members, options, dwhere)
    t = int(a_shape[0])
    states_id = members.get("states")
    has_states = isinstance(states_id, h5py.h5d.DatasetID)
    if has_states and (len(states_id.shape) != 2 or states_id.shape[0] != t):
        raise UserError(
            f"{dwhere}: states has shape {tuple(states_id.shape)} but actions has {t} steps"
        )
    obs_id = members.get("obs")
    obs = _members(obs_id) if isinstance(obs_id, h5py.h5g.GroupID) else {}
    shapes = _obs_shapes(obs, t, dwhere)
    ee_key, ee_from_state = _ee_key(shapes, options, dwhere, ee_named)
    cams, low_dim = _streams(shapes, ee_key, ee_from_state, members, demo, options, dwhere)
    instruction, instruction_source, task = _instruction(
        gid, file_instruction, env_name, where, dwhere
    )
    key = f"{key_prefix}{_attr(gid, 'key') or demo}"
    return _DemoRecord(
        file=where,
        demo=demo,
        key=key,
        length=t,
        instruction=str(instruction),
        task=str(task),
        action_key=action_key,
        action_dim=tuple(int(x) for x in a_shape[1:]),
        ee_key=ee_key,
        ee_from_state=ee_from_state,
        low_dim=tuple(low_dim),
        cameras=tuple(
            (
                cam,
                _CameraIndex(
                    rgb=entry.get("rgb"),
                    depth=entry.get("depth"),
                    seg=entry.get("seg"),
                    intrinsics=entry.get("intrinsics"),
                    extrinsics=entry.get("extrinsics"),
                ),
            )
            for cam, entry in sorted(cams.items())
        ),
        instruction_source=instruction_source,
        extras=_extras(members, t, dwhere),
        states=has_states,
    )


def _actions(
    members: dict[str, Any], options: ReaderOptions, dwhere: str
) -> tuple[str, tuple[int, ...]]:
    """The demo's action key and its [T, A] shape (T > 0)."""
    action_key = next((k for k in options.action_keys if k in members), None)
    if action_key is None or not isinstance(members[action_key], h5py.h5d.DatasetID):
        raise UserError(f"{dwhere}: missing required key 'actions'")
    a_shape = members[action_key].shape
    if len(a_shape) != 2:
        raise UserError(f"{dwhere}: actions must be [T, A], got shape {a_shape}")
    if int(a_shape[0]) == 0:
        raise UserError(f"{dwhere}: empty episode (0 steps)")
    return action_key, tuple(int(x) for x in a_shape)


def _obs_shapes(
    obs: dict[str, Any], t: int, dwhere: str
) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """Shape and dtype of every obs/ dataset, each `t` steps long."""
    shapes: dict[str, tuple[tuple[int, ...], np.dtype]] = {}
    for name in sorted(obs):
        if not isinstance(obs[name], h5py.h5d.DatasetID):
            continue
        shape = tuple(int(x) for x in obs[name].shape)
        n = shape[0] if shape else 0
        if n != t:
            raise UserError(
                f"{dwhere}: obs/{name} has {n} steps but actions has {t} "
                f"(actions and observations differ in length)"
            )
        shapes[name] = (shape, obs[name].dtype)
    return shapes


def _ee_key(
    shapes: dict[str, tuple[tuple[int, ...], np.dtype]],
    options: ReaderOptions,
    dwhere: str,
    ee_named: str | None = None,
) -> tuple[str, bool]:
    """The end-effector position's obs key, and whether it is a state's first 3 entries;
    `ee_named`: the key the file says it is (a conversion's), tried first unless the user
    named keys."""
    candidates = options.ee_candidates
    if ee_named and options.ee_pos_keys is None:
        candidates = (ee_named, *candidates)
    ee_key = next((k for k in candidates if k in shapes), None)
    ee_from_state = False
    if ee_key is None and options.state_fallback:
        ee_key = next(
            (
                k
                for k in options.state_keys
                if k in shapes and len(shapes[k][0]) == 2 and shapes[k][0][1] >= 3
            ),
            None,
        )
        ee_from_state = ee_key is not None
    if ee_key is None:
        keys = (*options.ee_candidates, *(options.state_keys if options.state_fallback else ()))
        raise UserError(
            f"{dwhere}: missing required key: none of obs/{{{', '.join(keys)}}}"
            " (end-effector position; name it with --ee-pos-key / ReaderOptions.ee_pos_keys; "
            f"obs has: {', '.join(sorted(shapes)) or 'nothing'})"
        )
    if not ee_from_state and shapes[ee_key][0][1:] != (3,):
        raise UserError(f"{dwhere}: obs/{ee_key} must be [T, 3], got {shapes[ee_key][0]}")
    return ee_key, ee_from_state


def _streams(
    shapes: dict[str, tuple[tuple[int, ...], np.dtype]],
    ee_key: str,
    ee_from_state: bool,
    members: dict[str, Any],
    demo: str,
    options: ReaderOptions,
    dwhere: str,
) -> tuple[dict[str, dict[str, Any]], list[tuple[str, tuple[int, ...]]]]:
    """The wanted cameras' streams and matrices, and the low-dim observations."""
    base = f"data/{demo}/obs/"
    cams: dict[str, dict[str, Any]] = {}
    all_cams: set[str] = set()
    low_dim = []
    for name, (shape, dtype) in shapes.items():
        if name == ee_key and not ee_from_state:
            continue
        split = _split_camera(name)
        if (
            split is not None
            and split[1] == "rgb"
            and len(shape) == 4
            and shape[-1] not in (1, 3)  # 1: grayscale, read as RGB below
            and options.wants_camera(split[0])
        ):
            # An image by its name and layout, with the wrong channels: never low-dim data.
            raise UserError(
                f"{dwhere}: obs/{name} is an image stream [T, H, W, C] with {shape[-1]} "
                f"channel(s) (shape {list(shape)}); RGB needs 3 (or 1, grayscale). Fix this "
                f"episode, or leave the camera out (--camera / [data].cameras without "
                f"{split[0]!r})"
            )
        gray = split is not None and split[1] == "rgb" and _is_gray(shape)
        if (
            split is None
            or len(shape) < 3
            or (split[1] == "rgb" and not gray and (len(shape) != 4 or shape[-1] != 3))
        ):
            low_dim.append((name, shape[1:]))
            continue
        cam, kind = split
        all_cams.add(cam)
        if options.wants_camera(cam):
            if kind == "rgb":  # an int16 image would wrap modulo 256: refuse it at open
                check_rgb_dtype(dtype, f"{dwhere}: camera {cam!r} (obs/{name})")
            if gray:
                warn_once(
                    f"gray:{cam}",
                    f"{dwhere}: obs/{name} is a grayscale image stream (shape {list(shape)}); "
                    f"camera {cam!r} is read as RGB with three equal channels",
                )
            cams.setdefault(cam, {})[kind] = _Stream(base + name, shape, dtype, gray)
    camera_id = members.get("camera")
    if isinstance(camera_id, h5py.h5g.GroupID):
        for cam, cam_id in _members(camera_id).items():
            if not isinstance(cam_id, h5py.h5g.GroupID):
                continue
            all_cams.add(cam)
            if not options.wants_camera(cam):
                continue
            entry = cams.setdefault(cam, {})
            for mat in _members(cam_id):
                if mat in ("intrinsics", "extrinsics"):
                    entry[mat] = f"data/{demo}/camera/{cam}/{mat}"
    options.missing_cameras(sorted(all_cams), dwhere)
    return cams, low_dim


def _is_gray(shape: tuple[int, ...]) -> bool:
    """[T, H, W] or [T, H, W, 1]: one channel of pixels."""
    return len(shape) == 3 or (len(shape) == 4 and shape[-1] == 1)


def _extras(members: dict[str, Any], t: int, dwhere: str) -> tuple[str, ...]:
    """Which of rewards and dones the demo has, each [T] (or [T, 1]); those the writer
    filled in for a source without them (`FILLED_ATTR`) are not data and not listed."""
    extras = []
    for name in ("rewards", "dones"):
        m = members.get(name)
        if isinstance(m, h5py.h5d.DatasetID) and not h5py.h5a.exists(m, FILLED_ATTR.encode()):
            if m.shape[:1] != (t,) or len(m.shape) > 2 or (len(m.shape) == 2 and m.shape[1] != 1):
                raise UserError(f"{dwhere}: {name} must be [{t}], got shape {m.shape}")
            extras.append(name)
    return tuple(extras)


def _instruction(
    gid: h5py.h5g.GroupID, file_instruction: Any, env_name: str | None, where: str, dwhere: str
) -> tuple[str, str, str]:
    """(instruction, where it came from, task) of a demo."""
    ep_meta: dict[str, Any] = {}
    raw_meta = _attr(gid, "ep_meta")
    if isinstance(raw_meta, str):
        try:
            parsed = json.loads(raw_meta)
            ep_meta = parsed if isinstance(parsed, dict) else {}
        except json.JSONDecodeError:
            log.warning("%s: attribute ep_meta is not valid JSON; ignored", dwhere)
    # A "lang" the project's writer stored is kept even when empty (an empty instruction
    # round-trips as empty); only files without any instruction fall back to their name.
    if isinstance(file_instruction, str) and file_instruction:
        instruction, instruction_source = file_instruction, "problem_info"
    elif isinstance(ep_meta.get("lang"), str):
        instruction, instruction_source = ep_meta["lang"], "ep_meta"
    elif env_name:  # robomimic: env_args names the environment ("Lift")
        instruction, instruction_source = env_name, "env_args"
    else:
        instruction, instruction_source = instruction_from_filename(where), "file name"
    task = _attr(gid, "task") or ep_meta.get("task") or instruction
    return str(instruction), instruction_source, str(task)


def _open_read(path: str) -> h5py.File:
    return h5py.File(path, "r")


class _Hdf5Source:
    """Reads episodes of indexed files through an LRU of open handles."""

    def __init__(self, options: ReaderOptions, max_open: int = 8) -> None:
        self.options = options
        self.handles: HandleCache[h5py.File] = HandleCache(
            _open_read, h5py.File.close, maxsize=max_open
        )

    def _file(self, path: str) -> h5py.File:
        try:
            return self.handles.get(path)
        except OSError as err:
            raise UserError(f"{path}: cannot open HDF5 file: {err}") from None

    def _read(self, path: str, dataset: str, index: Any = slice(None)) -> np.ndarray:
        try:
            return self._file(path)[dataset][index]
        except (OSError, KeyError) as err:
            raise UserError(
                f"{path}: cannot read {dataset} (corrupt or truncated?): {err}"
            ) from None

    def _lazy(
        self,
        rec: _DemoRecord,
        stream: _Stream,
        dtype: np.dtype,
        squeeze: bool,
        rgb_camera: str | None = None,
    ) -> LazyArray:
        """A stream read on indexing; `rgb_camera`: RGB frames of that camera, brought to
        uint8 by `collage.data.frames` (never cast: float [0, 1] would turn black)."""
        path = rec.file
        shape = stream.shape[:-1] if squeeze else stream.shape
        if stream.gray:  # one stored channel, handed out as three
            shape = (*stream.shape[:3], 3)
            squeeze = len(stream.shape) == 4
        orientation = self.options.image_orientation
        # Float-stored frames (depth, float images) are checked; integer pixels cannot be NaN.
        check = np.dtype(stream.dtype).kind in "fc"
        key = stream.dataset.rsplit("/", 1)[-1]

        def load(index: Index) -> np.ndarray:
            selector, inverse, single = normalize_index(index, stream.shape[0])
            frames = self._read(path, stream.dataset, selector)
            if check:
                times = np.arange(stream.shape[0])[selector]
                check_finite(
                    np.asarray(frames).reshape((-1, *stream.shape[1:])),
                    file=path,
                    episode=rec.key,
                    key=f"obs/{key}",
                    times=times,
                )
            if inverse is not None:
                frames = frames[inverse]
            if squeeze:
                frames = frames[..., 0]
            if rgb_camera is not None:
                frames = to_uint8(frames, f"{path}: {stream.dataset}", rgb_camera)
            if stream.gray:
                frames = np.repeat(np.asarray(frames)[..., None], 3, axis=-1)
            return orient(np.asarray(frames, dtype=dtype), orientation, single=single)

        params = f"orientation={orientation}" + (",gray-to-rgb" if stream.gray else "")
        stored = StoredBytes("hdf5", path, stream.dataset, params=params)
        return LazyArray(shape, dtype, load, stored=stored)

    def _read_small(self, rec: _DemoRecord, gid: Any, name: str) -> np.ndarray:
        """A whole dataset, read through the low-level API (no wrapper objects)."""
        try:
            ds = h5py.h5d.open(gid, name.encode())
            out = np.empty(ds.shape, ds.dtype)
            if out.size:
                ds.read(h5py.h5s.ALL, h5py.h5s.ALL, out)
        except (OSError, KeyError) as err:
            raise UserError(
                f"{rec.file}: cannot read data/{rec.demo}/{name} (corrupt or truncated?): {err}"
            ) from None
        return out

    def _attrs(self, rec: _DemoRecord, gid: Any) -> dict[str, Any]:
        manager = h5py.AttributeManager(h5py.Group(gid))
        out = {}
        for name in manager:
            if name in SKIPPED_ATTRS:  # never read the big ones
                continue
            out[name] = _decode(manager[name])
        return out

    def build(self, rec: _DemoRecord) -> Episode:
        try:
            gid = h5py.h5g.open(self._file(rec.file).id, f"data/{rec.demo}".encode())
        except (OSError, KeyError) as err:
            raise UserError(f"{rec.file}: cannot open data/{rec.demo}: {err}") from None

        def numeric(name: str) -> np.ndarray:
            arr = self._read_small(rec, gid, name)
            check_finite(arr, file=rec.file, episode=rec.key, key=name)
            return arr.astype(np.float32)

        actions = numeric(rec.action_key)
        ee_pos = numeric(f"obs/{rec.ee_key}")
        if rec.ee_from_state:
            ee_pos = np.ascontiguousarray(ee_pos.reshape(rec.length, -1)[:, :3])
        low_dim = {name: numeric(f"obs/{name}") for name, _ in rec.low_dim}
        rewards = numeric("rewards").reshape(-1) if "rewards" in rec.extras else None
        dones = (
            (self._read_small(rec, gid, "dones").reshape(-1) != 0).astype(np.uint8)
            if ("dones" in rec.extras)
            else None
        )
        root = self._file(rec.file).id
        cameras = {}
        for cam_name, ci in rec.cameras:

            def stream(s: _Stream | None, dtype: Any, rgb: str | None = None) -> LazyArray | None:
                if s is None:
                    return None
                squeeze = len(s.shape) == 4 and s.shape[-1] == 1
                return self._lazy(rec, s, np.dtype(dtype), squeeze, rgb)

            def matrix(path: str | None) -> np.ndarray | None:
                return None if path is None else self._read_small(rec, root, path)

            seg_dtype = ci.seg.dtype if ci.seg is not None else np.uint8
            k = matrix(ci.intrinsics)
            frames = ci.rgb or ci.depth or ci.seg
            if k is not None and frames is not None:  # calibration follows the read frames
                k = orient_intrinsics(k, self.options.image_orientation, *frames.shape[1:3])
            cameras[cam_name] = Camera(
                rgb=stream(ci.rgb, np.uint8, cam_name),
                depth=stream(ci.depth, np.float32),
                segmentation=stream(ci.seg, seg_dtype),
                intrinsics=k,
                extrinsics=matrix(ci.extrinsics),
            )
        attrs_raw = self._attrs(rec, gid)
        attrs = {
            k: v
            for k, v in attrs_raw.items()
            if k not in RESERVED_DEMO_ATTRS and isinstance(v, bool | int | float | str)
        }
        if "source" in attrs_raw and "episode_key" in attrs_raw:  # written by write_robomimic
            end = int(attrs_raw.get("end", -1))
            provenance = Provenance(
                source=str(attrs_raw["source"]),
                episode_key=str(attrs_raw["episode_key"]),
                task=rec.task,
                start=int(attrs_raw.get("start", 0)),
                end=None if end < 0 else end,
                fingerprint=str(attrs_raw.get("source_fingerprint", "")),
            )
        else:
            provenance = Provenance(source=rec.file, episode_key=rec.demo, task=rec.task)
        return Episode(
            key=rec.key,
            instruction=rec.instruction,
            actions=actions,
            ee_pos=ee_pos,
            low_dim=low_dim,
            cameras=cameras,
            provenance=provenance,
            attrs=attrs,
            rewards=rewards,
            dones=dones,
            states=self._states(rec, gid) if rec.states else None,
        )

    def _states(self, rec: _DemoRecord, gid: Any) -> np.ndarray:
        """The simulator states, float64 as stored (a replay needs every bit), checked
        like every other float array: a NaN state cannot be replayed."""
        states = self._read_small(rec, gid, "states")
        check_finite(states, file=rec.file, episode=rec.key, key="states", float32=False)
        return states


def describe(rec: _DemoRecord) -> EpisodeInfo:
    """What an episode holds, from the index alone (no array is read)."""
    cams = {}
    for name, ci in rec.cameras:
        streams = {}
        for stream, s in (("rgb", ci.rgb), ("depth", ci.depth), ("segmentation", ci.seg)):
            if s is not None:
                shape = (*s.shape[1:3], 3) if s.gray else s.shape[1:]
                streams[stream] = shape[:-1] if stream != "rgb" and shape[-1:] == (1,) else shape
        cams[name] = streams
    return EpisodeInfo(
        key=rec.key,
        length=rec.length,
        task=rec.task,
        actions=rec.action_dim,
        ee_pos=(3,),
        low_dim=dict(rec.low_dim),
        cameras=cams,
        ee_pos_key=rec.ee_meta[0],
        ee_from_state=rec.ee_meta[1],
        extras=(*rec.extras, *(("states",) if rec.states else ())),
    )


def hdf5_files(path: Path) -> list[Path]:
    """The HDF5 files a folder holds (sorted; searched below it if none at top level, to
    `SEARCH_DEPTH` folders deep and `SEARCH_ENTRIES` entries: `collage info /` or a home
    folder must not walk the whole file system). A search that reaches a bound is a
    `UserError` saying so: files found before it would be only some of them."""
    files = sorted(p for p in path.iterdir() if p.suffix.lower() in HDF5_SUFFIXES and p.is_file())
    return files or _search(path)


SEARCH_DEPTH = 6  # folders below the one given (LIBERO and robomimic trees need 1 or 2)
SEARCH_ENTRIES = 100_000  # names looked at in all (a few seconds on a network file system)


def _search(root: Path) -> list[Path]:
    """HDF5 files below `root`, breadth first, within the bounds; symlinked folders are
    not followed (a link to a parent would loop)."""
    found: list[Path] = []
    level, seen = [root], 0
    for depth in range(SEARCH_DEPTH + 1):
        below: list[Path] = []
        for folder in level:
            try:
                entries = list(os.scandir(folder))
            except OSError:  # unreadable folder (permissions): not a dataset of ours
                continue
            seen += len(entries)
            if seen > SEARCH_ENTRIES:
                raise _search_bound(root, f"more than {SEARCH_ENTRIES:,} files and folders")
            for e in entries:
                if e.is_dir(follow_symlinks=False):
                    below.append(Path(e.path))
                elif Path(e.name).suffix.lower() in HDF5_SUFFIXES and e.is_file():
                    found.append(Path(e.path))
        if not below:
            return sorted(found)
        if depth == SEARCH_DEPTH:
            raise _search_bound(root, f"folders more than {SEARCH_DEPTH} levels deep")
        level = below
    return sorted(found)


def _search_bound(root: Path, what: str) -> UserError:
    return UserError(
        f"{root}: no HDF5 file at its top level, and the search below it stopped at {what} "
        "(it is not a dataset folder, or too large to search): give the folder that holds "
        "the dataset's files, or one file"
    )


def _split_records(records: list[_DemoRecord], split: str, where: Path) -> list[_DemoRecord]:
    """The demos of filter key `split` (robomimic's `mask/<split>`) in every file."""
    keep: list[_DemoRecord] = []
    for file in dict.fromkeys(r.file for r in records):
        masks = read_masks(Path(file))
        if split not in masks:
            raise UserError(
                f"{file}: no filter key {split!r} (mask/{split}) for --split; it has: "
                f"{', '.join(sorted(masks)) or 'no mask/ group'}"
            )
        names = set(masks[split])
        keep.extend(r for r in records if r.file == file and r.demo in names)
    if not keep:
        raise UserError(f"{where}: filter key {split!r} selects no demo")
    return keep


def _masks_of(records: Sequence[_DemoRecord]) -> dict[str, list[int]]:
    """Each filter key as positions among `records` (robomimic masks, kept by convert)."""
    files = {
        f: {name: set(demos) for name, demos in read_masks(Path(f)).items()}
        for f in dict.fromkeys(r.file for r in records)
    }
    names = sorted({m for masks in files.values() for m in masks})
    out = {}
    for name in names:
        idx = [i for i, r in enumerate(records) if r.demo in files[r.file].get(name, ())]
        if idx:
            out[name] = idx
    return out


def robots_of(env_args: dict[str, Any] | None) -> str:
    """robosuite's robot(s) from robomimic's `env_args` ("Panda"), or ""."""
    robots = ((env_args or {}).get("env_kwargs") or {}).get("robots")
    if isinstance(robots, str):
        return robots
    return ", ".join(r for r in robots if isinstance(r, str)) if isinstance(robots, list) else ""


def control_fps(env_args: dict[str, Any] | None) -> float | None:
    """robosuite's control frequency from robomimic's `env_args`, or None."""
    freq = ((env_args or {}).get("env_kwargs") or {}).get("control_freq")
    return float(freq) if isinstance(freq, int | float) and freq > 0 else None


def open_hdf5(path: Path, options: ReaderOptions, files: Sequence[Path] | None = None) -> Dataset:
    """Open one robomimic/LIBERO HDF5 file or a folder of them."""
    # Absolute paths: provenance and fingerprints name the file actually read.
    path = Path(os.path.abspath(path))
    if path.is_dir():
        files = list(files) if files is not None else hdf5_files(path)
        if not files:
            raise UserError(f"{path}: no HDF5 files in folder")
        records: list[_DemoRecord] = []
        for file in files:
            file = Path(os.path.abspath(file))
            prefix = f"{file.relative_to(path).with_suffix('').as_posix()}/"
            records.extend(_index_file(file, options, prefix))
    else:
        records = _index_file(path, options, "")
    if options.split is not None:
        records = _split_records(records, options.split, path)
    if options.selects:
        keep = options.select(
            range(len(records)), [(r.instruction, r.task) for r in records], str(path)
        )
        records = [records[i] for i in keep]
    _check_action_widths(records, path)
    source = _Hdf5Source(options)
    first = Path(records[0].file)
    log.info("%s: %d episodes in %d file(s)", path, len(records), len({r.file for r in records}))
    episodes = LazyEpisodes(records, source.build, describe)
    _warn_instructions(path, records)
    env_args = read_env_args(first)
    kept = read_env_args(first, "source_meta") or {}  # what a conversion kept of its source
    return Dataset(
        episodes,
        path=str(path),
        format="robomimic-hdf5",
        meta={
            "files": sorted({r.file for r in records}),
            "action_key": ", ".join(sorted({r.action_key for r in records})),
            "env_args": env_args,
            "embodiment": robots_of(env_args) or str(kept.get("embodiment") or ""),
            "index": episodes,
            "ee_pos": ee_pos_meta(r.ee_meta for r in records),
            "instruction_source": _instruction_sources(records, kept),
            "masks": _masks_of(records),
            **_fps(env_args, kept),
            **({"source_meta": kept} if kept else {}),
        },
    )


def _check_action_widths(records: Sequence[_DemoRecord], path: Path) -> None:
    """One action width per dataset, checked from the index: a policy has one output
    layer, and a width that changes inside the data would otherwise stop a run only
    when training stacks the episodes, stages later."""
    first = records[0]
    other = next((r for r in records if r.action_dim != first.action_dim), None)
    if other is None:
        return
    n = len({r.action_dim for r in records})
    raise UserError(
        f"{path}: actions differ in width inside the dataset ({n} widths): "
        f"{first.file}: data/{first.demo} has {list(first.action_dim)}, "
        f"{other.file}: data/{other.demo} has {list(other.action_dim)}; keep the episodes "
        "of one width (--episodes, --tasks) or split the data into separate datasets"
    )


def _instruction_sources(records: Sequence[_DemoRecord], kept: dict[str, Any]) -> list[str]:
    """Where the instructions came from: the source's, when a conversion recorded it (the
    writer stores every instruction as `ep_meta` / `problem_info`, whatever its origin)."""
    sources = kept.get("instruction_source")
    if isinstance(sources, list) and sources and all(isinstance(x, str) for x in sources):
        return list(sources)
    return sorted({r.instruction_source for r in records})


def _fps(env_args: dict[str, Any] | None, kept: dict[str, Any]) -> dict[str, Any]:
    """`fps` and `fps_source`: robosuite's control frequency, else the converted source's
    frame rate, else nothing (never a guess)."""
    if fps := control_fps(env_args):
        return {"fps": fps, "fps_source": "env_args control_freq"}
    fps = kept.get("fps")
    if isinstance(fps, int | float) and not isinstance(fps, bool) and fps > 0:
        source = str(kept.get("fps_source") or "the source")
        suffix = " (kept by convert)"
        return {
            "fps": float(fps),
            "fps_source": source if source.endswith(suffix) else source + suffix,
        }
    return {}


def _warn_instructions(path: Path, records: Sequence[_DemoRecord]) -> None:
    sources = {r.instruction_source for r in records}
    if sources <= {"file name", "env_args"}:
        names = sorted({r.instruction for r in records})
        what = "the environment name in env_args" if sources == {"env_args"} else "the file name"
        warn_once(
            str(path),
            f"{path}: no language instructions in the data; using {what} "
            f"as every episode's instruction ({', '.join(map(repr, names[:3]))}"
            f"{', ...' if len(names) > 3 else ''})",
        )
    elif any(r.instruction == "" for r in records):
        n = sum(r.instruction == "" for r in records)
        warn_once(str(path), f"{path}: {n} of {len(records)} episodes have an empty instruction")
