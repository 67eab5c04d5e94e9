"""Write episodes as one robomimic-layout HDF5 file (the layout in docs/datasets.md).

robomimic and STRAP train on this file as it is (`rewards` and `dones` included, which
robomimic's `SequenceDataset` reads by default); provenance (absolute source path, episode
key, task, start, end and the source episode's content fingerprint) goes into each demo's
attributes so a selected set can be traced back.

The same episodes give the same bytes: no dataset records its creation time, and
compression is deterministic. HDF5 writes through `DeferredErrorFile`, so a full disk is
one clean error instead of a crash inside the HDF5 library.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from collage.atomic import DeferredErrorFile, atomic_file, disk_full_error, signals_deferred
from collage.data.checks import check_finite
from collage.data.episode import Dataset, Episode, episode_fingerprint
from collage.data.frames import to_uint8
from collage.errors import UserError
from collage.progress import track

log = logging.getLogger(__name__)

# Attribute names the writer owns; Episode.attrs entries with these names are not copied.
RESERVED_DEMO_ATTRS = frozenset(
    {
        "num_samples",
        "ep_meta",
        "key",
        "source",
        "episode_key",
        "task",
        "start",
        "end",
        "source_fingerprint",
    }
)
DEFAULT_ENV_META: dict[str, Any] = {"env_name": "unknown", "type": 0, "env_kwargs": {}}
# What a reader's `Dataset.meta` says about its source that a conversion keeps, in
# `data.attrs["source_meta"]` (the HDF5 reader reads it back): the frame rate, the robot,
# where instructions came from, the source layout's own descriptors.
KEPT_META = (
    "fps",
    "fps_source",
    "embodiment",
    "instruction_source",
    "action_key",
    "action_names",
    "codebase_version",
    "name",
)
FILLED_ATTR = "filled"  # on rewards / dones the source did not have: written, not data
GZIP_LEVEL = 1  # twice lzf's write time here, 20% smaller files, the same read speed


def _scalar_attr(value: Any) -> Any | None:
    """An HDF5-storable scalar for `value`, or None if it is not a scalar/str."""
    if isinstance(value, bool | np.bool_):
        return np.bool_(value)
    if isinstance(value, int | float | np.integer | np.floating):
        return value
    if isinstance(value, str):
        return value
    return None


def _image_chunks(shape: tuple[int, ...]) -> tuple[int, ...]:
    # One frame per chunk: a reader asking for frame t decodes exactly that frame.
    return (1, *shape[1:])


class _DiskFull(Exception):
    """Raised inside the writer to stop early once the output file reports a failed write."""


def _write_frames(
    group: h5py.Group,
    name: str,
    data: Any,
    dtype: np.dtype,
    out: DeferredErrorFile,
    where: tuple[str, str],
    check: Callable[[], None],
    rgb_camera: str | None = None,
) -> None:
    """`rgb_camera`: the frames are that camera's RGB (brought to uint8 by
    `collage.data.frames`: an in-memory episode's float frames are never cast)."""
    shape = tuple(int(s) for s in data.shape)
    ds = group.create_dataset(
        name,
        shape=shape,
        dtype=dtype,
        chunks=_image_chunks(shape) if shape[0] > 0 else None,
        # gzip, not lzf: h5py's lzf leaves its hash table uninitialised, so the same frames
        # can compress to different bytes; zlib is deterministic (and readable without h5py).
        compression="gzip" if shape[0] > 0 else None,
        compression_opts=GZIP_LEVEL if shape[0] > 0 else None,
        track_times=False,
    )
    # Copy in blocks so a lazy source (video, JPEG) never has to sit in memory whole.
    block = 64
    for start in range(0, shape[0], block):
        stop = min(start + block, shape[0])
        frames = np.asarray(data[slice(start, stop)])
        if rgb_camera is not None:
            frames = to_uint8(frames, f"{where[0]}: episode {where[1]}: obs/{name}", rgb_camera)
        if frames.dtype.kind == "f":
            check_finite(
                frames,
                file=where[0],
                episode=where[1],
                key=f"obs/{name}",
                times=np.arange(start, stop),
                float32=np.dtype(dtype) == np.float32,
            )
        ds[start:stop] = frames.astype(dtype, copy=False)
        if out.error is not None:
            raise _DiskFull
        check()  # Ctrl-C / SIGTERM stop here, between writes, never inside one


def _source(ep: Episode) -> str:
    """Where the episode came from: the reader's file (absolute), or the episode's key."""
    return ep.provenance.source if ep.provenance else ""


def _check_episode(ep: Episode, where: str) -> None:
    t = len(ep)
    if t == 0:
        raise UserError(f"{where}: episode {ep.key!r} is empty (0 steps)")
    name = f"{where}: episode {ep.key!r}"
    if ep.actions.ndim != 2:
        raise UserError(f"{name}: actions must be [T, A], got {ep.actions.shape}")
    if ep.ee_pos.shape != (t, 3):
        raise UserError(f"{name}: ee_pos must be [{t}, 3], got {ep.ee_pos.shape}")
    for name, arr in ep.low_dim.items():
        if arr.shape[0] != t:
            raise UserError(
                f"{where}: episode {ep.key!r} obs {name!r} has {arr.shape[0]} steps, actions {t}"
            )
    for key, value in (("rewards", ep.rewards), ("dones", ep.dones)):
        if value is not None and np.asarray(value).reshape(-1).shape != (t,):
            raise UserError(
                f"{where}: episode {ep.key!r} {key} must be [{t}], got {np.asarray(value).shape}"
            )
    src = _source(ep) or where
    arrays = {
        "actions": ep.actions,
        "obs/ee_pos": ep.ee_pos,
        "rewards": ep.rewards,
        **{f"obs/{k}": v for k, v in ep.low_dim.items()},
    }
    for key, arr in arrays.items():
        if arr is not None:
            check_finite(arr, file=src, episode=ep.key, key=key)
    if ep.states is not None and (ep.states.ndim != 2 or ep.states.shape[0] != t):
        raise UserError(
            f"{where}: episode {ep.key!r} states must be [{t}, S], got {ep.states.shape}"
        )
    if ep.states is not None:  # float64 in the file: no float32 range to respect
        check_finite(ep.states, file=src, episode=ep.key, key="states", float32=False)
    for cam_name, cam in ep.cameras.items():
        for stream in (cam.rgb, cam.depth, cam.segmentation):
            if stream is not None and stream.shape[0] != t:
                raise UserError(
                    f"{where}: episode {ep.key!r} camera {cam_name!r} has {stream.shape[0]} "
                    f"frames, actions {t}"
                )


def _dataset(group: h5py.Group, name: str, data: Any) -> None:
    group.create_dataset(name, data=data, track_times=False)


def _write_demo(
    group: h5py.Group,
    ep: Episode,
    out: DeferredErrorFile,
    where: str,
    check: Callable[[], None],
    ee_key: str,
) -> None:
    t = len(ep)
    group.attrs["num_samples"] = t
    group.attrs["key"] = ep.key  # demos are renamed demo_<i>; the key survives a round trip
    for key, value in ep.attrs.items():
        if key in RESERVED_DEMO_ATTRS:
            continue
        scalar = _scalar_attr(value)
        if scalar is None:
            log.debug("episode %s: attr %r is not a scalar, not written", ep.key, key)
            continue
        group.attrs[key] = scalar
    task = ep.task
    group.attrs["ep_meta"] = json.dumps({"lang": ep.instruction, "task": task})
    prov = ep.provenance
    source = prov.source if prov else ""
    if source and os.path.exists(source):
        source = os.path.abspath(source)  # a path as typed would not find it from elsewhere
    group.attrs["source"] = source
    group.attrs["episode_key"] = prov.episode_key if prov else ep.key
    group.attrs["task"] = task
    group.attrs["start"] = int(prov.start) if prov else 0
    group.attrs["end"] = int(prov.end) if prov and prov.end is not None else -1
    # The source episode's content: the provenance says what was read, not only where.
    group.attrs["source_fingerprint"] = (
        prov.fingerprint if prov and prov.fingerprint else episode_fingerprint(ep)
    )

    _dataset(group, "actions", np.asarray(ep.actions, dtype=np.float32))
    # robomimic reads rewards and dones by default, so they are always written; those the
    # source lacks are marked, and the reader does not hand them out as data.
    rewards = np.zeros(t, np.float32) if ep.rewards is None else ep.rewards
    _dataset(group, "rewards", np.asarray(rewards, dtype=np.float32).reshape(t))
    if ep.dones is None:  # robomimic's convention: done at the last step
        dones = np.zeros(t, np.int64)
        dones[-1] = 1
    else:
        dones = np.asarray(ep.dones).reshape(t).astype(np.int64)
    _dataset(group, "dones", dones)
    for name, value in (("rewards", ep.rewards), ("dones", ep.dones)):
        if value is None:
            group[name].attrs[FILLED_ATTR] = np.bool_(True)
    if ep.states is not None:
        _dataset(group, "states", np.asarray(ep.states, dtype=np.float64))
    obs = group.create_group("obs")
    _dataset(obs, ee_key, np.asarray(ep.ee_pos, dtype=np.float32))
    for name, arr in ep.low_dim.items():
        if name == ee_key:
            continue
        _dataset(obs, name, np.asarray(arr, dtype=np.float32))
    here = (_source(ep) or where, ep.key)
    for cam_name, cam in ep.cameras.items():
        if cam.rgb is not None:
            uint8 = np.dtype(np.uint8)
            _write_frames(obs, f"{cam_name}_image", cam.rgb, uint8, out, here, check, cam_name)
        if cam.depth is not None:
            f32 = np.dtype(np.float32)
            _write_frames(obs, f"{cam_name}_depth", cam.depth, f32, out, here, check)
        if cam.segmentation is not None:
            # uint8 unless the ids need a wider integer type (never wrap ids silently)
            seg_dtype = np.dtype(cam.segmentation.dtype)
            if seg_dtype.kind not in "iu":
                seg_dtype = np.dtype(np.uint8)
            _write_frames(obs, f"{cam_name}_mask", cam.segmentation, seg_dtype, out, here, check)
        if cam.intrinsics is not None or cam.extrinsics is not None:
            cg = group.require_group(f"camera/{cam_name}")
            if cam.intrinsics is not None:
                _dataset(cg, "intrinsics", np.asarray(cam.intrinsics, dtype=np.float64))
            if cam.extrinsics is not None:
                _dataset(cg, "extrinsics", np.asarray(cam.extrinsics, dtype=np.float64))


def write_robomimic(
    path: str | os.PathLike[str],
    episodes: Iterable[Episode],
    *,
    overwrite: bool = False,
    env_meta: Mapping[str, Any] | None = None,
    masks: Mapping[str, Iterable[int]] | None = None,
    ee_pos_source: Mapping[str, Any] | None = None,
    source_meta: Mapping[str, Any] | None = None,
    ee_pos_key: str = "ee_pos",
) -> Path:
    """Write `episodes` to `path` as robomimic HDF5, atomically; return the path.

    Demos are named demo_0..demo_{N-1} in input order. `env_meta` becomes `data.attrs
    ["env_args"]` (robomimic style). `masks` maps a filter key (e.g. "train") to episode
    indices, written under `mask/`. `ee_pos_source` is a reader's `Dataset.meta
    ["ee_pos"]`: when ee_pos is a state's first entries ("from_state") it is kept as
    `data.attrs["ee_pos_source"]`, so the file read back still says so. `source_meta`
    (`source_meta(ds)`: fps, robot, instruction source, ...) becomes `data.attrs
    ["source_meta"]`. `ee_pos_key` names the end-effector dataset under `obs/` (a
    robomimic source's own name, e.g. `robot0_eef_pos`, so its configs still find it;
    recorded in `data.attrs["ee_pos_key"]`). Refuses an existing `path` unless
    `overwrite`.
    """
    path = Path(path)
    meta = dict(DEFAULT_ENV_META if env_meta is None else env_meta)
    if ee_pos_source and ee_pos_source.get("from_state"):
        meta_ee = {"keys": list(ee_pos_source.get("keys") or []), "from_state": True}
    else:
        meta_ee = None
    n = total = 0
    # Signals deferred inside atomic_file: an interrupted write closes the file, then the
    # temporary is removed (KeyboardInterrupt: exit code 130 from the CLI).
    with atomic_file(path, overwrite=overwrite) as tmp, signals_deferred() as check:
        out = DeferredErrorFile(tmp)
        try:
            try:
                with h5py.File(out, "w") as f:
                    n, total = _write_file(f, path, episodes, meta, masks, out, check, ee_pos_key)
                    if meta_ee is not None and n:
                        f["data"].attrs["ee_pos_source"] = json.dumps(meta_ee)
                    if ee_pos_key != "ee_pos":
                        f["data"].attrs["ee_pos_key"] = ee_pos_key
                    if source_meta:
                        f["data"].attrs["source_meta"] = json.dumps(dict(source_meta))
            except _DiskFull:
                pass
            if out.error is None:
                out.fsync()
        finally:
            out.close()
        if out.error is not None:
            raise disk_full_error(path, out.error)
    log.info("wrote %d episodes (%d frames) to %s", n, total, path)
    return path


def _write_file(
    f: h5py.File,
    path: Path,
    episodes: Iterable[Episode],
    meta: dict[str, Any],
    masks: Mapping[str, Iterable[int]] | None,
    out: DeferredErrorFile,
    check: Callable[[], None],
    ee_key: str,
) -> tuple[int, int]:
    instructions: set[str] = set()
    tasks: set[str] = set()
    total = 0
    n = 0
    data = f.create_group("data")
    for i, ep in enumerate(
        track(episodes, desc=f"writing {path.name}", unit="ep", leave=False, disable=None)
    ):
        _check_episode(ep, str(path))
        _write_demo(data.create_group(f"demo_{i}"), ep, out, str(path), check, ee_key)
        f.flush()  # a full disk shows now, not when the file closes
        if out.error is not None:
            raise _DiskFull
        check()
        instructions.add(ep.instruction)
        tasks.add(ep.task)
        total += len(ep)
        n = i + 1
    if n == 0:
        raise UserError(f"{path}: no episodes to write")
    data.attrs["total"] = total
    data.attrs["env_args"] = json.dumps(meta)
    if len(instructions) == 1:
        (instruction,) = instructions
        problem = {
            "language_instruction": instruction,
            "problem_name": next(iter(tasks)) if len(tasks) == 1 else instruction,
        }
        data.attrs["problem_info"] = json.dumps(problem)
    if masks:
        mask_group = f.create_group("mask")
        for name, idx in masks.items():
            names = [f"demo_{int(j)}" for j in idx]
            mask_group.create_dataset(name, data=np.array(names, dtype="S"), track_times=False)
    return n, total


def _json_value(value: Any) -> Any:
    """`value` as JSON (a number, a string, a list of them), or None if it is not one."""
    if isinstance(value, bool | np.bool_):
        return bool(value)
    if isinstance(value, int | float | np.integer | np.floating):
        return value.item() if isinstance(value, np.generic) else value
    if isinstance(value, str):
        return value
    if isinstance(value, list | tuple):
        items = [_json_value(v) for v in value]
        return items if all(isinstance(v, str | int | float) for v in items) else None
    return None


def source_meta(ds: Dataset) -> dict[str, Any]:
    """What a conversion keeps of `ds`'s metadata (`KEPT_META`, where set), with the
    source's format and path: nothing is invented, absent entries stay absent."""
    kept = {k: v for k in KEPT_META if (v := _json_value(ds.meta.get(k))) not in (None, "", [])}
    earlier = ds.meta.get("source_meta") or {}  # a converted file converted again
    return {
        "format": earlier.get("format", ds.format),
        "path": earlier.get("path", ds.path),
        **kept,
    }


def ee_pos_key(ds: Dataset) -> str:
    """The `obs/` name to write end-effector positions under: a robomimic source's own
    (one `obs/<name>` key, not a state's first entries), else `ee_pos`."""
    info = ds.meta.get("ee_pos") or {}
    keys = info.get("keys") or []
    if len(keys) == 1 and not info.get("from_state") and str(keys[0]).startswith("obs/"):
        name = str(keys[0])[len("obs/") :]
        if name and "/" not in name:
            return name
    return "ee_pos"
