"""Read RLDS / TFDS datasets (Bridge, DROID, Open X-Embodiment) without TensorFlow.

A TFDS folder holds `features.json` (the feature spec), `dataset_info.json` and
`<name>-<split>.tfrecord-XXXXX-of-YYYYY` shards; each record is one episode, a
`tf.train.Example` whose step features are flattened (`steps/observation/image_0` holds
the episode's T JPEG frames). Opening reads every record once to index it, keeping only
lengths, instructions, small metadata and byte offsets; arrays are read back by offset
when an episode is accessed, JPEG frames when they are indexed.
"""

from __future__ import annotations

import json
import logging
import math
import os
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from collage.data.bounds import check_frame, check_step_shape
from collage.data.checks import check_finite
from collage.data.episode import Camera, Dataset, Episode, Index, LazyArray, Provenance
from collage.data.fingerprint import StoredBytes
from collage.data.lazy import EpisodeInfo, LazyEpisodes, ee_pos_meta, normalize_index, warn_once
from collage.data.options import ReaderOptions, orient
from collage.data.rlds_splits import choose, find_splits
from collage.data.tfexample import BYTES, FeatureSpans, WireError, decode_numeric, parse_example
from collage.data.tfrecord import iter_records
from collage.errors import UserError
from collage.progress import bar as progress_bar

log = logging.getLogger(__name__)

STEPS = "steps/"
OBS = "steps/observation/"
META = "episode_metadata/"
REWARD = STEPS + "reward"
DONE = STEPS + "is_terminal"


@dataclass(frozen=True)
class FeatureSpec:
    """One leaf of the TFDS feature spec."""

    cls: str  # Tensor, Scalar, Image, Text, ...
    shape: tuple[int, ...]
    dtype: str
    encoding: str  # jpeg/png for images, "none"/"bytes"/"zlib" for tensors

    @property
    def is_image(self) -> bool:
        return self.cls == "Image"

    @property
    def size(self) -> int:
        return int(math.prod(d for d in self.shape if d > 0)) if self.shape else 1


def _leaf(node: dict[str, Any], name: str) -> FeatureSpec:
    cls = node.get("pythonClassName", "").rsplit(".", 1)[-1]
    body = node.get("image") or node.get("tensor") or {}
    try:
        dims = tuple(int(d) for d in body.get("shape", {}).get("dimensions", []))
    except (TypeError, ValueError, AttributeError):
        raise UserError(f"feature {name}: its shape is not a list of sizes") from None
    dtype = "string" if "text" in node else str(body.get("dtype", "string"))
    encoding = str(body.get("encodingFormat") or body.get("encoding") or "none")
    return FeatureSpec(cls, dims, dtype, encoding)


def load_feature_spec(path: Path) -> dict[str, FeatureSpec]:
    """Flattened feature names (as stored in the Example) -> spec, from features.json."""
    try:
        root = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise UserError(f"{path}: cannot read the TFDS feature spec: {err}") from None
    out: dict[str, FeatureSpec] = {}

    def walk(node: dict[str, Any], prefix: str) -> None:
        if "featuresDict" in node:
            for name, sub in node["featuresDict"].get("features", {}).items():
                walk(sub, f"{prefix}{name}/")
        elif "sequence" in node:
            walk(node["sequence"].get("feature", {}), prefix)
        else:
            out[prefix.rstrip("/")] = _leaf(node, prefix.rstrip("/"))

    try:
        walk(root, "")
    except UserError as err:
        raise UserError(f"{path}: {err}") from None
    except (AttributeError, TypeError) as err:  # a node of the wrong kind
        raise UserError(f"{path}: not a TFDS feature spec: {err}") from None
    if not out:
        raise UserError(f"{path}: feature spec lists no features")
    return out


@dataclass(frozen=True)
class _EpisodeRecord:
    file: str
    record: int
    offset: int  # file offset of the record's data
    key: str
    length: int
    instruction: str
    has_instruction: bool  # False: `instruction` is the dataset name (none in the data)
    attrs: tuple[tuple[str, Any], ...]
    numeric: tuple[tuple[str, str, tuple[int, ...], np.ndarray, tuple[int, ...]], ...]
    # (role/name, kind, shape per step, spans [n, 2] relative to offset, wire types)
    cameras: tuple[tuple[str, tuple[int, ...], np.ndarray], ...]  # (name, HxWxC, spans)


@dataclass(frozen=True)
class _Plan:
    """Which Example features become which Episode fields."""

    action: str
    ee: str
    ee_is_state: bool
    low_dim: tuple[str, ...]
    cameras: tuple[str, ...]
    instruction: tuple[str, ...]
    attrs: tuple[str, ...]
    extras: tuple[tuple[str, str], ...] = ()  # (role, feature): reward, done


def _plan(spec: dict[str, FeatureSpec], options: ReaderOptions, where: str) -> _Plan:
    action = next((STEPS + k for k in options.action_keys if STEPS + k in spec), None)
    if action is None:
        raise UserError(
            f"{where}: missing required key: none of steps/{{{', '.join(options.action_keys)}}}"
            " (set ReaderOptions.action_keys)"
        )
    ee = next((OBS + k for k in options.ee_candidates if OBS + k in spec), None)
    ee_is_state = False
    if ee is None and options.state_fallback:
        ee = next((OBS + k for k in options.state_keys if OBS + k in spec), None)
        ee_is_state = ee is not None
    if ee is None:
        keys = (*options.ee_candidates, *(options.state_keys if options.state_fallback else ()))
        have = sorted(
            n[len(OBS) :]
            for n, s in spec.items()
            if n.startswith(OBS) and s.cls in ("Tensor", "Scalar")
        )
        raise UserError(
            f"{where}: missing required key: none of steps/observation/{{{', '.join(keys)}}}"
            " (end-effector position, or a state starting with xyz; name it with --ee-pos-key "
            f"or --state-key; observation tensors: {', '.join(have) or 'none'})"
        )
    for key in (action, ee):
        check_step_shape(tuple(d for d in spec[key].shape if d > 0), where, key)
    if spec[ee].size < 3:
        raise UserError(f"{where}: {ee} has {spec[ee].size} entries, need at least 3 (xyz)")
    cameras, low_dim, all_cameras = [], [], []
    for name, s in sorted(spec.items()):
        if not name.startswith(OBS):
            continue
        short = name[len(OBS) :].replace("/", ".")
        is_rgb = (s.is_image or (s.dtype == "uint8" and len(s.shape) == 3)) and (
            len(s.shape) == 3 and s.shape[-1] == 3
        )
        if is_rgb:
            if all(d > 0 for d in s.shape):  # -1: a size TFDS leaves open
                check_frame(s.shape, where, name)
            all_cameras.append(short)
            if options.wants_camera(short):
                cameras.append(name)
        elif (name != ee or ee_is_state) and (
            s.cls in ("Tensor", "Scalar") and s.dtype not in ("string", "bool")
        ):
            check_step_shape(tuple(d for d in s.shape if d > 0), where, name)
            low_dim.append(name)
    options.missing_cameras(all_cameras, where)
    instruction = tuple(
        p + k for k in options.instruction_keys for p in (STEPS, OBS, META) if p + k in spec
    )
    attrs = tuple(
        n for n, s in spec.items() if n.startswith(META) and not s.shape and n not in instruction
    )
    extras = tuple(
        (role, name) for role, name in (("reward", REWARD), ("done", DONE)) if name in spec
    )
    return _Plan(
        action, ee, ee_is_state, tuple(low_dim), tuple(cameras), instruction, attrs, extras
    )


def _text(data: bytes, fs: FeatureSpans) -> list[str]:
    return [data[s:e].decode("utf-8", errors="replace") for s, e in fs.spans]


def _numeric(data: bytes, fs: FeatureSpans) -> np.ndarray:
    return decode_numeric(fs.kind, [data[s:e] for s, e in fs.spans], fs.wires)


def _meta_value(data: bytes, fs: FeatureSpans, spec: FeatureSpec) -> Any:
    if fs.kind == BYTES:
        values = _text(data, fs)
        return values[0] if values else ""
    arr = _numeric(data, fs)
    if arr.size == 0:
        return None
    if spec.dtype == "bool":
        return bool(arr[0])
    return float(arr[0]) if arr.dtype.kind == "f" else int(arr[0])


def _index_record(
    data: bytes,
    offset: int,
    file: Path,
    record: int,
    spec: dict[str, FeatureSpec],
    plan: _Plan,
    default_instruction: str,
) -> _EpisodeRecord:
    where = f"{file}: record {record}"
    try:
        feats = parse_example(data)
    except (WireError, UnicodeDecodeError) as err:
        raise UserError(f"{where}: not a valid tf.train.Example (corrupt?): {err}") from None
    if plan.action not in feats:
        raise UserError(f"{where}: missing required key {plan.action}")
    act = feats[plan.action]
    a_dim = spec[plan.action].size
    n_act = act.count() if act.kind != "int64" else len(_numeric(data, act))
    if a_dim == 0 or n_act % a_dim:
        raise UserError(f"{where}: {plan.action} has {n_act} values, not a multiple of {a_dim}")
    t = n_act // a_dim
    if t == 0:
        raise UserError(f"{where}: empty episode (0 steps)")
    numeric = []
    roles = (
        ("action", plan.action),
        ("ee", plan.ee),
        *((n, n) for n in plan.low_dim),
        *plan.extras,
    )
    for role, name in roles:
        fs = feats.get(name)
        if fs is None:
            if role in ("action", "ee"):
                raise UserError(f"{where}: missing required key {name}")
            continue
        n = fs.count() if fs.kind == "float" else len(_numeric(data, fs))
        if n != t * spec[name].size:
            raise UserError(
                f"{where}: {name} has {n // max(spec[name].size, 1)} steps but actions has {t} "
                "(actions and observations differ in length)"
            )
        spans = np.array(fs.spans, np.int64).reshape(-1, 2)
        numeric.append((role, fs.kind, spec[name].shape, spans, fs.wires))
    cameras = []
    for name in plan.cameras:
        fs = feats.get(name)
        if fs is None:
            continue
        if len(fs.spans) != t:
            raise UserError(
                f"{where}: {name} has {len(fs.spans)} frames but actions has {t} "
                "(actions and observations differ in length)"
            )
        cameras.append(
            (
                name[len(OBS) :].replace("/", "."),
                spec[name].shape,
                np.array(fs.spans, np.int64).reshape(-1, 2),
            )
        )
    instruction = ""
    for name in plan.instruction:
        if name in feats:
            instruction = next((s for s in _text(data, feats[name]) if s.strip()), "")
            if instruction:
                break
    attrs = tuple(
        (name[len(META) :], v)
        for name in plan.attrs
        if name in feats and (v := _meta_value(data, feats[name], spec[name])) is not None
    )
    return _EpisodeRecord(
        file=str(file),
        record=record,
        offset=offset,
        key=f"{file.name}/{record}",
        length=t,
        instruction=instruction or default_instruction,
        has_instruction=bool(instruction),
        attrs=attrs,
        numeric=tuple(numeric),
        cameras=tuple(cameras),
    )


def _read_spans(f: Any, base: int, spans: np.ndarray) -> list[bytes]:
    out = []
    for s, e in spans:
        f.seek(base + int(s))
        out.append(f.read(int(e - s)))
    return out


def _decode_frame(buf: bytes, shape: tuple[int, ...], where: str) -> np.ndarray:
    if len(buf) == math.prod(shape):  # raw uint8 tensor bytes
        return np.frombuffer(buf, np.uint8).reshape(shape)
    import cv2

    img = cv2.imdecode(np.frombuffer(buf, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise UserError(f"{where}: cannot decode image frame (corrupt JPEG/PNG?)")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


class _RldsSource:
    def __init__(self, options: ReaderOptions, plan: _Plan) -> None:
        self.options = options
        self.plan = plan

    def _camera(
        self, rec: _EpisodeRecord, name: str, shape: tuple[int, ...], spans: np.ndarray
    ) -> LazyArray:
        orientation = self.options.image_orientation
        where = f"{rec.file}: record {rec.record} camera {name}"

        def load(index: Index) -> np.ndarray:
            selector, inverse, single = normalize_index(index, rec.length)
            picked = spans[selector]
            with open(rec.file, "rb") as f:
                raw = _read_spans(f, rec.offset, picked.reshape(-1, 2))
            frames = (
                np.stack([_decode_frame(b, shape, where) for b in raw])
                if raw
                else (np.zeros((0, *shape), np.uint8))
            )
            if single:
                frames = frames[0]
            elif inverse is not None:
                frames = frames[inverse]
            return orient(frames, orientation, single=single)

        stored = StoredBytes(
            "ranges",
            rec.file,
            ident=f"record {rec.record}/{name}",
            ranges=tuple((rec.offset + int(s), int(e - s)) for s, e in spans),
            params=f"orientation={orientation}",
        )
        return LazyArray((rec.length, *shape), np.uint8, load, stored=stored)

    def build(self, rec: _EpisodeRecord) -> Episode:
        arrays: dict[str, np.ndarray] = {}
        names = {"action": self.plan.action, "ee": self.plan.ee, "reward": REWARD, "done": DONE}
        with open(rec.file, "rb") as f:
            for role, kind, shape, spans, wires in rec.numeric:
                chunks = _read_spans(f, rec.offset, spans)
                arr = decode_numeric(kind, chunks, wires).reshape(rec.length, *shape)
                check_finite(arr, file=rec.file, episode=rec.key, key=names.get(role, role))
                arrays[role] = arr.astype(np.float32)
        ee = arrays["ee"].reshape(rec.length, -1)[:, :3]
        low_dim = {
            name[len(OBS) :].replace("/", "."): arr
            for name, arr in arrays.items()
            if name not in ("action", "ee", "reward", "done")
        }
        rewards = arrays["reward"].reshape(-1) if "reward" in arrays else None
        dones = (arrays["done"].reshape(-1) != 0).astype(np.uint8) if "done" in arrays else None
        actions = arrays["action"].reshape(rec.length, -1)
        cameras = {
            name: Camera(rgb=self._camera(rec, name, shape, spans))
            for name, shape, spans in rec.cameras
        }
        return Episode(
            key=rec.key,
            instruction=rec.instruction,
            actions=np.ascontiguousarray(actions),
            ee_pos=np.ascontiguousarray(ee),
            low_dim=low_dim,
            cameras=cameras,
            provenance=Provenance(source=rec.file, episode_key=rec.key, task=rec.instruction),
            attrs=dict(rec.attrs),
            rewards=rewards,
            dones=dones,
        )


def describe(plan: _Plan, rec: _EpisodeRecord) -> EpisodeInfo:
    """What an episode holds, from the index alone."""
    shapes = {role: shape for role, _, shape, _, _ in rec.numeric}
    return EpisodeInfo(
        key=rec.key,
        length=rec.length,
        task=rec.instruction,
        actions=shapes["action"],
        ee_pos=(3,),
        low_dim={
            name[len(OBS) :].replace("/", "."): shape
            for name, shape in shapes.items()
            if name not in ("action", "ee", "reward", "done")
        },
        cameras={name: {"rgb": shape} for name, shape, _ in rec.cameras},
        ee_pos_key=plan.ee,
        ee_from_state=plan.ee_is_state,
        extras=tuple(f"{role}s" for role, _ in plan.extras if role in shapes),
    )


def rlds_shards(path: Path) -> list[Path]:
    return sorted(p for p in path.iterdir() if p.is_file() and ".tfrecord" in p.name)


def open_rlds(path: Path, options: ReaderOptions) -> Dataset:
    """Open an RLDS/TFDS folder: index every shard, return a lazy `Dataset`."""
    path = Path(os.path.abspath(path))
    spec_path = path / "features.json"
    if not spec_path.exists():
        raise UserError(f"{path}: features.json missing (the TFDS feature spec is needed)")
    spec = load_feature_spec(spec_path)
    plan = _plan(spec, options, str(spec_path))
    name = path.name
    info_path = path / "dataset_info.json"
    if info_path.exists():
        try:
            name = json.loads(info_path.read_text()).get("name", name)
        except json.JSONDecodeError:
            log.warning("%s: not valid JSON; ignored", info_path)
    shards = rlds_shards(path)
    if not shards:
        raise UserError(f"{path}: no *.tfrecord* shards")
    splits = find_splits(path, shards)
    split = choose(path, splits, options.split)
    shards = splits.shards[split]
    if splits.absent:
        warn_once(
            f"{path}:absent-splits",
            f"{path}: dataset_info.json declares split(s) {', '.join(splits.absent)}, "
            "but no shard file holds them",
        )
    records: list[_EpisodeRecord] = []
    total = sum(s.stat().st_size for s in shards)
    with progress_bar(
        total=total, unit="B", unit_scale=True, desc=f"indexing {name}", leave=False, disable=None
    ) as bar:
        for shard in shards:
            for i, rec in enumerate(iter_records(shard, verify=options.verify_checksums)):
                records.append(_index_record(rec.data, rec.offset, shard, i, spec, plan, name))
                bar.update(len(rec.data) + 16)
    if not records:
        raise UserError(f"{path}: the shards hold no episodes")
    if options.selects:
        keep = options.select(range(len(records)), [(r.instruction,) for r in records], str(path))
        records = [records[i] for i in keep]
    log.info("%s: %d episodes in %d shard(s)", path, len(records), len(shards))
    if not any(r.has_instruction for r in records):
        warn_once(
            str(path),
            f"{path}: no language instructions (none of "
            f"{', '.join(options.instruction_keys)} holds text); using the dataset name "
            f"{name!r} as every episode's instruction",
        )
    episodes = LazyEpisodes(records, _RldsSource(options, plan).build, partial(describe, plan))
    return Dataset(
        episodes,
        path=str(path),
        format="rlds",
        # RLDS datasets name no robot: an Open X-Embodiment builder is one robot's data
        meta={
            "name": name,
            "embodiment": name,
            "shards": [str(s) for s in shards],
            "split": split,  # the one read; "splits": shards per split in the folder
            "splits": splits.counts(),
            "absent_splits": splits.absent,  # declared in dataset_info.json, no shard
            "index": episodes,
            "action_key": plan.action,
            "ee_pos": ee_pos_meta([(plan.ee, plan.ee_is_state)]),
            "instruction_source": (
                [f"features {', '.join(plan.instruction)}"]
                * any(r.has_instruction for r in records)
                + ["dataset name"] * (not all(r.has_instruction for r in records))
            ),
        },
    )
