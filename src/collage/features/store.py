"""The embedding store: per (dataset fingerprint, encoder id, cameras) one folder holding a
memory-mappable `[N_rows, D]` float32 `vectors.npy`, and `meta.json` (episode keys,
offsets, encoder metadata) written last as the completion mark.

Crash safety. Rows are cut into fixed shards of `shard_rows`; each shard is computed in
full, written into its byte range of a preallocated `vectors.npy.partial`, flushed to
disk, and only then committed by atomically creating `done/<shard>.json`. A run killed
at any moment (kill -9) leaves committed shards intact and at most one shard half
written but uncommitted; the next run recomputes exactly the uncommitted shards. Model
batches never cross a shard boundary and are cut the same way every run, so a resumed
run is bitwise identical to an uninterrupted one. The folder name hashes the dataset
fingerprint, the encoder id (weights included) and, for a GPU, the device type, so a
changed dataset, encoder or device never finds stale vectors (meta.json records the
device); `plan.json` pins the layout (rows, dim, shard size, batch
size) and a mismatch starts the folder afresh. The fingerprint covers exactly the streams
the encoder reads (`Encoder.reads()`: RGB of its cameras for visual, instructions for
language, ...), so a broken camera never blocks another modality.

Damage. Every time a completed folder is opened its cheap facts are checked (meta.json
parses and agrees with vectors.npy's header and size; `checksums.json`, written before
meta.json, is there, every file has its recorded size, and the small files and any file
whose mtime changed since commit match their blake2b: `collage.integrity.check_on_open`);
`embed_dataset` rebuilds a damaged folder with one warning, `load_embeddings` refuses it
with one line. `collage cache verify` checks every byte on demand. A full disk is found
when the vectors file is preallocated, before any work.

Speed and memory. A background thread runs `encoder.prepare` (decode, resize, flow,
point clouds) up to `prefetch` batches ahead while the main thread runs the model;
shards are written with plain file writes (no growing mapping), so memory is bounded by
one shard plus the prefetch queue, whatever the dataset's size.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import hashlib
import json
import logging
import os
import re
import shutil
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from collage.atomic import (
    disk_full_as_user_error,
    dumps_json,
    make_dir,
    partial_prefix,
    remove_stale_partials,
)
from collage.data.episode import Dataset
from collage.errors import UserError
from collage.features.base import Encoder
from collage.features.prefetch import Prefetcher
from collage.features.types import FrameEmbeddings
from collage.hashing import stable_hash
from collage.integrity import MANIFEST, check_on_open, read_manifest, write_manifest

log = logging.getLogger(__name__)

LAYOUT = "collage-embeddings/1"
VECTORS = "vectors.npy"
PARTIAL = "vectors.npy.partial"
META = "meta.json"
PLAN = "plan.json"


def store_dir(
    cache_dir: str | os.PathLike[str],
    dataset: Dataset,
    encoder: Encoder,
    cameras: Sequence[str] | None = None,
    episodes: tuple[int, int] | None = None,
) -> Path:
    """The folder holding `dataset`'s embeddings by `encoder` (it may not exist yet); with
    `episodes`, the folder of that part of a sharded store (`embed_part`).

    GPU and CPU floats differ, so a GPU's vectors get a folder of their own (CPU folders
    keep the name they always had)."""
    from collage.devices import device_type, is_cuda

    cams = list(cameras) if cameras is not None else None
    fp = dataset_fingerprint(dataset, encoder, cams)
    ident: dict[str, Any] = {
        "layout": LAYOUT,
        "dataset": fp,
        "encoder": encoder.id,
        "cameras": cams,
    }
    if is_cuda(encoder.device):
        ident["device"] = device_type(encoder.device)
    part = ""
    if episodes is not None:
        ident["episodes"] = list(episodes)
        part = f"-episodes-{episodes[0]}-{episodes[1]}"
    key = stable_hash(ident)
    name = re.sub(r"[^A-Za-z0-9_.-]+", "_", encoder.name)
    return Path(cache_dir) / f"{name}-{fp[:12]}-{key[:16]}{part}"


def dataset_fingerprint(dataset: Dataset, encoder: Encoder, cameras: Sequence[str] | None) -> str:
    """The fingerprint of what `encoder` reads of `dataset` (its streams, these cameras)."""
    return dataset.fingerprint_of(encoder.reads(), cameras)


@dataclass(frozen=True)
class _Plan:
    """The whole store's layout (every episode's rows, cut into `shard_rows` blocks) and
    which blocks this folder holds: all of them, or a part's (`part`: its episode range
    and its blocks)."""

    offsets: np.ndarray
    keys: tuple[str, ...]
    dim: int
    shard_rows: int
    batch_size: int
    part: tuple[tuple[int, int], tuple[int, int]] | None = None  # (episodes, blocks)

    @property
    def n_rows(self) -> int:
        return int(self.offsets[-1])

    @property
    def n_shards(self) -> int:
        return (self.n_rows + self.shard_rows - 1) // self.shard_rows

    @property
    def blocks(self) -> range:
        """The blocks this folder holds."""
        return range(*self.part[1]) if self.part else range(self.n_shards)

    @property
    def rows(self) -> tuple[int, int]:
        """The store rows this folder's vectors file holds."""
        b = self.blocks
        return (
            min(self.n_rows, b.start * self.shard_rows),
            min(self.n_rows, b.stop * self.shard_rows),
        )

    def shard(self, s: int) -> tuple[int, int]:
        return s * self.shard_rows, min(self.n_rows, (s + 1) * self.shard_rows)

    def as_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "layout": LAYOUT,
            "n_rows": self.n_rows,
            "dim": self.dim,
            "shard_rows": self.shard_rows,
            "batch_size": self.batch_size,
            "offsets_hash": hashlib.blake2b(self.offsets.tobytes(), digest_size=16).hexdigest(),
        }
        if self.part:  # absent for a whole store, whose plan.json stays as it always was
            out["part"] = {"episodes": list(self.part[0]), "blocks": list(self.part[1])}
        return out


def part_blocks(offsets: np.ndarray, shard_rows: int, episodes: tuple[int, int]) -> tuple[int, int]:
    """The blocks a part holds: those whose first row lies in its episodes' rows. Parts
    over consecutive episode ranges thus hold consecutive blocks, each block is computed
    by exactly one part, and with the whole store's batches (which never cross a block),
    which is what makes the joined vectors the unsharded store's, bit for bit."""
    a, b = episodes

    def first_block_at_or_after(row: int) -> int:
        return -(-row // shard_rows)

    return first_block_at_or_after(int(offsets[a])), first_block_at_or_after(int(offsets[b]))


def _json_bytes(path: Path, obj: Any) -> bytes:
    return (dumps_json(obj, what=str(path), indent=1) + "\n").encode()


def _write_json(path: Path, obj: Any, data: bytes | None = None) -> None:
    data = _json_bytes(path, obj) if data is None else data
    tmp = path.with_name(f"{partial_prefix(path.name)}tmp.partial")
    with disk_full_as_user_error(path):
        try:
            with open(tmp, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)
    _fsync_dir(path.parent)


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def _locked(root: Path) -> Iterator[None]:
    # One writer per store folder; the OS drops the lock if the holder is killed.
    with open(root / ".lock", "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


_META_KEYS = {
    "layout": str,
    "n_rows": int,
    "dim": int,
    "offsets": list,
    "episode_keys": list,
    "encoder_id": str,
    "dataset_fingerprint": str,
    "per_episode": bool,
}


def is_entry(root: Path) -> bool:
    """Whether `root` looks like a completed store folder (its completion mark beside its
    plan or vectors; other caches' entries have a meta.json too)."""
    return (root / META).is_file() and ((root / PLAN).is_file() or (root / VECTORS).exists())


def _read_meta_checked(root: Path) -> tuple[dict[str, Any] | None, list[str]]:
    try:
        meta = json.loads((root / META).read_text())
    except FileNotFoundError:
        return None, [f"{META} is missing"]
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        return None, [f"{META} is not readable JSON ({err})"]
    if not isinstance(meta, dict):
        return None, [f"{META} is not a JSON object"]
    bad = [k for k, t in _META_KEYS.items() if not isinstance(meta.get(k), t)]
    if bad:
        return None, [f"{META} lacks or garbles {', '.join(bad)}"]
    if meta["layout"] != LAYOUT:
        return None, [f"{META}: layout {meta['layout']!r}, expected {LAYOUT!r}"]
    problems = []
    if len(meta["offsets"]) != len(meta["episode_keys"]) + 1 or (
        meta["offsets"] and meta["offsets"][-1] != meta["n_rows"]
    ):
        problems.append(f"{META}: offsets do not match n_rows and the episode keys")
    return meta, problems


def check_entry(root: str | os.PathLike[str]) -> list[str]:
    """The checks run every time a completed store folder is opened: meta.json parses and
    is complete, vectors.npy's header says [n_rows, dim] float32, its size is exactly
    header + data, and `checksums.json` is there and its files pass `check_on_open`
    (sizes; hashes of small files and of files touched since commit)."""
    root = Path(root)
    meta, problems = _read_meta_checked(root)
    if meta is None:
        return problems
    path = root / VECTORS
    try:
        with open(path, "rb") as f:
            version = np.lib.format.read_magic(f)
            read_header = (
                np.lib.format.read_array_header_1_0
                if version == (1, 0)
                else np.lib.format.read_array_header_2_0
            )
            shape, fortran, dtype = read_header(f)
            header = f.tell()
        size = path.stat().st_size
    except FileNotFoundError:
        return [*problems, f"{VECTORS} is missing"]
    except (OSError, ValueError) as err:
        return [*problems, f"{VECTORS} has no readable .npy header ({err})"]
    want = (_file_rows(meta), meta["dim"])
    if tuple(shape) != want or dtype != np.float32 or fortran:
        problems.append(f"{VECTORS} holds {dtype} {tuple(shape)}, {META} says float32 {want}")
    elif size != header + want[0] * want[1] * 4:
        problems.append(
            f"{VECTORS} has {size} bytes, expected {header + want[0] * want[1] * 4} "
            "(truncated or appended to)"
        )
    if read_manifest(root) is None:
        return [*problems, f"{MANIFEST} is missing"]
    return problems + check_on_open(root)


def _file_rows(meta: dict[str, Any]) -> int:
    """Rows of a folder's vectors file: the whole store's, or its part's."""
    part = meta.get("part")
    if isinstance(part, dict) and isinstance(part.get("rows"), list) and len(part["rows"]) == 2:
        return int(part["rows"][1]) - int(part["rows"][0])
    return int(meta["n_rows"])


def load_embeddings(root: str | os.PathLike[str]) -> FrameEmbeddings | None:
    """A completed store folder as `FrameEmbeddings` (vectors memory-mapped), else None.

    A folder whose completion mark exists but whose cheap checks fail (`check_entry`) is
    refused with one line naming what is wrong; so is one part of a sharded store (its
    parts are read as one store once `join_parts` has joined them).
    """
    root = Path(root)
    meta_path = root / META
    if not meta_path.is_file():
        return None
    problems = check_entry(root)
    if problems:
        raise DamagedEntry(root, problems)
    meta = json.loads(meta_path.read_text())
    if "part" in meta:
        a, b = meta["part"]["episodes"]
        raise UserError(
            f"{root}: one part of a sharded store (episodes {a}-{b}); join its "
            "parts (collage.features.store.join_parts) to read them as one store"
        )
    vectors = np.load(root / VECTORS, mmap_mode="r")
    return FrameEmbeddings(
        vectors=vectors,
        offsets=np.asarray(meta["offsets"], dtype=np.int64),
        episode_keys=tuple(meta["episode_keys"]),
        encoder_id=meta["encoder_id"],
        dataset_fingerprint=meta["dataset_fingerprint"],
        per_episode=bool(meta["per_episode"]),
    )


class DamagedEntry(UserError):
    """A completed store folder that fails its checks."""

    def __init__(self, root: Path, problems: list[str]) -> None:
        self.root = root
        self.problems = problems
        super().__init__(
            f"{root}: damaged embedding store entry: {'; '.join(problems)} "
            "(delete the folder, or embed again to rebuild it)"
        )


def read_meta(root: str | os.PathLike[str]) -> dict[str, Any]:
    """The metadata of a completed store folder."""
    root = Path(root)
    meta, problems = _read_meta_checked(root)
    if meta is None or problems:
        raise DamagedEntry(root, problems)
    return meta


def _clear(root: Path) -> None:
    """Remove a folder's contents except its lock: a fresh start in the same place."""
    for name in (PARTIAL, VECTORS, META, PLAN, MANIFEST):
        (root / name).unlink(missing_ok=True)
    shutil.rmtree(root / "done", ignore_errors=True)


def _make_plan(
    dataset: Dataset,
    encoder: Encoder,
    batch_size: int,
    shard_rows: int,
    episodes: tuple[int, int] | None = None,
) -> _Plan:
    rows, keys = [], []
    for ep in dataset:
        rows.append(encoder.rows(ep))
        keys.append(ep.key)
    offsets = np.concatenate([[0], np.cumsum(rows, dtype=np.int64)]).astype(np.int64)
    part = None if episodes is None else (episodes, part_blocks(offsets, shard_rows, episodes))
    return _Plan(offsets, tuple(keys), int(encoder.dim), shard_rows, batch_size, part)


def _preallocate(path: Path, rows: int, dim: int) -> None:
    """A `[rows, dim]` float32 .npy file at `path`, its blocks reserved (zeros)."""
    if rows == 0:  # nothing to map: a part whose episodes begin no block
        with open(path, "wb") as f:
            np.save(f, np.zeros((0, dim), np.float32), allow_pickle=False)
        return
    arr = np.lib.format.open_memmap(path, mode="w+", dtype=np.float32, shape=(rows, dim))
    del arr  # only the header and the file size are needed: shards fill it in
    # Reserve the blocks now: a full disk fails here, before hours of embedding, not in
    # the middle of a shard.
    fd = os.open(path, os.O_RDWR)
    try:
        if hasattr(os, "posix_fallocate"):
            os.posix_fallocate(fd, 0, os.fstat(fd).st_size)
    finally:
        os.close(fd)


def _start_folder(root: Path, plan: _Plan) -> None:
    """Reuse the folder if its plan matches; otherwise clear it and preallocate."""
    plan_path = root / PLAN
    # VECTORS without META: killed between the final rename and the metadata write.
    if plan_path.is_file() and ((root / PARTIAL).is_file() or (root / VECTORS).is_file()):
        if json.loads(plan_path.read_text()) == plan.as_json():
            return
        log.warning("%s: layout changed, starting this store afresh", root)
    _clear(root)
    remove_stale_partials(root)
    tmp = root / f"{partial_prefix(PARTIAL)}tmp.partial"
    try:
        with disk_full_as_user_error(root / VECTORS):
            lo, hi = plan.rows
            _preallocate(tmp, hi - lo, plan.dim)
        os.replace(tmp, root / PARTIAL)
    finally:
        tmp.unlink(missing_ok=True)
    (root / "done").mkdir(exist_ok=True)
    _write_json(plan_path, plan.as_json())


def _data_offset(path: Path) -> int:
    with open(path, "rb") as f:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            np.lib.format.read_array_header_1_0(f)
        else:
            np.lib.format.read_array_header_2_0(f)
        return f.tell()


def _shard_batches(
    encoder: Encoder,
    dataset: Dataset,
    plan: _Plan,
    cameras: Sequence[str] | None,
    lo: int,
    hi: int,
) -> Iterator[np.ndarray]:
    """Model inputs of rows [lo, hi) as `[rows, cameras, ...]` batches of at most
    `batch_size` images; cut identically on every run (the resume guarantee)."""
    bs = plan.batch_size
    acc: list[np.ndarray] = []
    acc_rows, acc_cams = 0, -1
    offsets = plan.offsets
    e = int(np.searchsorted(offsets, lo, side="right")) - 1
    while e < len(plan.keys) and offsets[e] < hi:
        a, b = max(lo, int(offsets[e])), min(hi, int(offsets[e + 1]))
        if a < b:
            ep = dataset[e]
            base = int(offsets[e])
            for s in range(a, b, bs):
                units = encoder.prepare(ep, cameras, s - base, min(b, s + bs) - base)
                cams = units.shape[1]
                per_batch = max(1, bs // cams)
                if acc and cams != acc_cams:
                    yield np.concatenate(acc)
                    acc, acc_rows = [], 0
                acc_cams = cams
                i = 0
                while i < len(units):
                    take = min(per_batch - acc_rows, len(units) - i)
                    acc.append(units[i : i + take])
                    acc_rows += take
                    i += take
                    if acc_rows == per_batch:
                        yield np.concatenate(acc)
                        acc, acc_rows = [], 0
        e += 1
    if acc:
        yield np.concatenate(acc)


def embed_dataset(
    dataset: Dataset,
    encoder: Encoder,
    cache_dir: str | os.PathLike[str],
    *,
    batch_size: int = 64,
    cameras: Sequence[str] | None = None,
    progress: bool = True,
    shard_rows: int = 2048,
    prefetch: int = 4,
) -> FrameEmbeddings:
    """Embed every frame (per-episode encoders: every episode) of `dataset`, cached.

    Returns the completed store at once when it exists; otherwise computes the missing
    shards (resuming an interrupted run) and returns the memory-mapped result.
    `batch_size` counts model inputs (frames × cameras) per forward pass.
    """
    root = _embed(
        dataset,
        encoder,
        cache_dir,
        None,
        batch_size=batch_size,
        cameras=cameras,
        progress=progress,
        shard_rows=shard_rows,
        prefetch=prefetch,
    )
    result = load_embeddings(root)
    assert result is not None
    return result


def embed_part(
    dataset: Dataset,
    encoder: Encoder,
    cache_dir: str | os.PathLike[str],
    episodes: tuple[int, int],
    *,
    batch_size: int = 64,
    cameras: Sequence[str] | None = None,
    progress: bool = True,
    shard_rows: int = 2048,
    prefetch: int = 4,
) -> Path:
    """One part of `dataset`'s store, for the episodes `[a, b)`: the store's blocks whose
    first row lies in those episodes (`part_blocks`), computed exactly as `embed_dataset`
    computes them. Parts over consecutive ranges covering every episode join
    (`join_parts`) into the unsharded store, bit for bit. Returns the part's folder."""
    a, b = episodes
    if not 0 <= a < b <= len(dataset):
        raise UserError(f"episodes {a}-{b}: not a range of the dataset's {len(dataset)} episodes")
    return _embed(
        dataset,
        encoder,
        cache_dir,
        (a, b),
        batch_size=batch_size,
        cameras=cameras,
        progress=progress,
        shard_rows=shard_rows,
        prefetch=prefetch,
    )


def _embed(
    dataset: Dataset,
    encoder: Encoder,
    cache_dir: str | os.PathLike[str],
    episodes: tuple[int, int] | None,
    *,
    batch_size: int,
    cameras: Sequence[str] | None,
    progress: bool,
    shard_rows: int,
    prefetch: int,
) -> Path:
    """The completed folder of the store (or of its part `episodes`), computed if needed."""
    from collage.progress import bar as tqdm  # tqdm, or in a stage a report to the driver

    if batch_size < 1 or shard_rows < 1:
        raise UserError("--batch-size: batch size and shard rows must be >= 1")
    if getattr(encoder, "trainable", False) and not getattr(encoder, "ready", True):
        raise UserError(
            f"encoder {encoder.name}: not trained; fit it on the prior or load a model first"
        )
    cams = list(cameras) if cameras is not None else None
    if cams and len(dataset):  # a misspelt camera fails before the store folder is made
        first = dataset[0]
        for n in cams:
            if n not in first.cameras:
                raise UserError(
                    f"--embed-camera {n}: episode {first.key} has no such camera "
                    f"(has: {', '.join(sorted(first.cameras)) or 'none'})"
                )
    root = store_dir(cache_dir, dataset, encoder, cams, episodes)
    with contextlib.suppress(DamagedEntry):  # rebuilt below, under the lock
        if _is_complete(root):
            return root
    created = not root.exists()
    make_dir(root)
    try:
        _embed_locked(
            root, dataset, encoder, cams, episodes, batch_size, shard_rows, prefetch, progress, tqdm
        )
        return root
    except UserError:
        # A bad input found before any shard was committed leaves no store folder behind.
        if created and not any((root / "done").glob("*.json")):
            shutil.rmtree(root, ignore_errors=True)
        raise


def _is_complete(root: Path) -> bool:
    """Whether `root` is a completed folder that passes its cheap checks (DamagedEntry if
    it is complete but fails them)."""
    if not (root / META).is_file():
        return False
    problems = check_entry(root)
    if problems:
        raise DamagedEntry(root, problems)
    return True


def _embed_locked(
    root: Path,
    dataset: Dataset,
    encoder: Encoder,
    cams: list[str] | None,
    episodes: tuple[int, int] | None,
    batch_size: int,
    shard_rows: int,
    prefetch: int,
    progress: bool,
    tqdm: Any,
) -> None:
    with _locked(root):
        if _sound_or_cleared(root):  # another process finished it
            return
        plan = _make_plan(dataset, encoder, batch_size, shard_rows, episodes)
        if (root / PLAN).is_file():
            # Keep the batch size an interrupted run started with: batches decide the bits.
            old = json.loads((root / PLAN).read_text())
            if (
                old.get("batch_size") != batch_size
                and {**old, "batch_size": batch_size} == plan.as_json()
            ):
                log.info(
                    "%s: resuming with the batch size it started with (%s)", root, old["batch_size"]
                )
                plan = dataclasses.replace(plan, batch_size=old["batch_size"])
        _start_folder(root, plan)
        done_dir = root / "done"
        pending = [s for s in plan.blocks if not (done_dir / f"{s:06d}.json").exists()]
        if pending:
            log.info("%s: %d of %d shards to compute", root, len(pending), len(plan.blocks))
            _compute(root, dataset, encoder, cams, plan, pending, prefetch, progress, tqdm)
        known = None
        if (root / PARTIAL).exists():
            bad, known = _check_shards(root / PARTIAL, done_dir, plan)
            if bad:  # recompute what did not read back as written, once
                log.warning(
                    "%s: shard(s) %s did not read back as committed; recomputing", root, bad[:5]
                )
                _compute(root, dataset, encoder, cams, plan, bad, prefetch, progress, tqdm)
                bad, known = _check_shards(root / PARTIAL, done_dir, plan)
            if bad:
                raise UserError(
                    f"{root / PARTIAL}: shard(s) {bad[:5]} do not read back as "
                    "written twice in a row (a failing disk?)"
                )
        _finish(root, dataset, encoder, cams, plan, known)


def _sound_or_cleared(root: Path) -> bool:
    """Whether `root` is a sound completed folder; a damaged one is cleared (one warning)
    so the caller rebuilds it."""
    try:
        return _is_complete(root)
    except DamagedEntry as err:
        log.warning("%s: damaged (%s); rebuilding it", root, "; ".join(err.problems))
        _clear(root)
        return False


def _compute(
    root: Path,
    dataset: Dataset,
    encoder: Encoder,
    cams: list[str] | None,
    plan: _Plan,
    pending: list[int],
    prefetch: int,
    progress: bool,
    tqdm: Any,
) -> None:
    def make(s: int) -> Iterator[np.ndarray]:
        lo, hi = plan.shard(s)
        return _shard_batches(encoder, dataset, plan, cams, lo, hi)

    todo_rows = sum(plan.shard(s)[1] - plan.shard(s)[0] for s in pending)
    first, last = plan.rows
    bar = tqdm(
        total=last - first,
        initial=last - first - todo_rows,
        unit="row",
        desc=f"embed {encoder.name}",
        disable=not progress,
    )
    header = _data_offset(root / PARTIAL)
    feeder = Prefetcher(make, pending, prefetch)
    buf: np.ndarray | None = None
    pos = 0
    try:
        with open(root / PARTIAL, "r+b") as out:
            for kind, s, units in feeder:
                lo, hi = plan.shard(s)
                if buf is None:
                    buf, pos = np.empty((hi - lo, plan.dim), dtype=np.float32), 0
                if kind == "batch":
                    vec = encoder.encode_rows(units)
                    if vec.shape != (len(units), plan.dim):
                        raise RuntimeError(
                            f"{encoder.name} gave {vec.shape}, expected ({len(units)}, {plan.dim})"
                        )
                    buf[pos : pos + len(vec)] = vec
                    pos += len(vec)
                    bar.update(len(vec))
                    continue
                if pos != hi - lo:
                    raise RuntimeError(f"shard {s}: {pos} rows computed, {hi - lo} expected")
                with disk_full_as_user_error(root / VECTORS):
                    out.seek(header + (lo - first) * plan.dim * 4)
                    out.write(buf.tobytes())
                    out.flush()
                    os.fsync(out.fileno())
                # The commit: only now does this shard count as done.
                _write_json(
                    root / "done" / f"{s:06d}.json",
                    {
                        "rows": [lo, hi],
                        "blake2b": hashlib.blake2b(buf.tobytes(), digest_size=16).hexdigest(),
                    },
                )
                buf = None
                if s == pending[-1]:
                    break
    finally:
        feeder.close()
        bar.close()


def _finish(
    root: Path,
    dataset: Dataset,
    encoder: Encoder,
    cams: list[str] | None,
    plan: _Plan,
    vectors_checksum: tuple[int, str] | None,
) -> None:
    missing = [s for s in plan.blocks if not (root / "done" / f"{s:06d}.json").exists()]
    if missing:
        raise RuntimeError(f"{root}: shards {missing[:5]} not committed")
    known = {VECTORS: vectors_checksum} if vectors_checksum else {}
    if (root / PARTIAL).exists():
        os.replace(root / PARTIAL, root / VECTORS)
        _fsync_dir(root)
    meta = {
        "layout": LAYOUT,
        "dataset_fingerprint": dataset_fingerprint(dataset, encoder, cams),
        "dataset_streams": list(encoder.reads()),
        "dataset_path": os.path.abspath(dataset.path) if dataset.path else "",
        "dataset_format": dataset.format,
        "encoder_id": encoder.id,
        "encoder": encoder.metadata(),
        "device": encoder.device,  # where the vectors were computed
        "modality": encoder.family,
        "per_episode": bool(encoder.per_episode),
        "cameras": cams,
        "n_rows": plan.n_rows,
        "dim": plan.dim,
        "episode_keys": list(plan.keys),
        "offsets": [int(o) for o in plan.offsets],
        "shard_rows": plan.shard_rows,
        "batch_size": plan.batch_size,
    }
    if plan.part:  # what join_parts checks and the name of the store the parts make
        episodes = plan.part[0]
        meta["part"] = {
            "episodes": list(episodes),
            "blocks": list(plan.part[1]),
            "rows": list(plan.rows),
            "whole": store_dir(root.parent, dataset, encoder, cams).name,
        }
    data = _json_bytes(root / META, meta)
    # Checksums first, the completion mark last: a complete folder always has both.
    with disk_full_as_user_error(root / MANIFEST):
        write_manifest(root, [] if known else [VECTORS], pending={META: data}, known=known)
    _write_json(root / META, meta, data)
    shutil.rmtree(root / "done", ignore_errors=True)


def _check_shards(path: Path, done: Path, plan: _Plan) -> tuple[list[int], tuple[int, str]]:
    """Read every committed shard back and compare it with the hash recorded at commit:
    what a completed folder holds is what was computed (a torn or lost write is caught
    here; its commit mark is removed so it is recomputed). Returns the bad shards and the
    file's (size, checksum), computed in the same pass."""
    header = _data_offset(path)
    bad = []
    whole = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as f:
        whole.update(f.read(header))
        first = plan.rows[0]
        for s in plan.blocks:
            lo, hi = plan.shard(s)
            f.seek(header + (lo - first) * plan.dim * 4)
            block = f.read((hi - lo) * plan.dim * 4)
            whole.update(block)
            got = hashlib.blake2b(block, digest_size=16).hexdigest()
            marker = done / f"{s:06d}.json"
            try:
                want = json.loads(marker.read_text()).get("blake2b")
            except (OSError, json.JSONDecodeError):
                want = None
            if got != want:
                bad.append(s)
                marker.unlink(missing_ok=True)
    return bad, (path.stat().st_size, whole.hexdigest())


_SAME_IN_EVERY_PART = (
    "layout",
    "n_rows",
    "dim",
    "offsets",
    "episode_keys",
    "encoder_id",
    "dataset_fingerprint",
    "cameras",
    "shard_rows",
    "batch_size",
)


def join_parts(parts: Sequence[str | os.PathLike[str]], cache_dir: str | os.PathLike[str]) -> Path:
    """Join the parts of one sharded store (folders `embed_part` completed, in episode
    order, covering every episode) into the whole store in `cache_dir`: the folder,
    vectors and metadata `embed_dataset` would have written, byte for byte.

    The join is one sequential copy of the vectors (measured in
    benchmarks/bench_embed_shards.py), which also re-hashes every part against the
    checksum recorded when it was committed, so a part damaged since is refused rather
    than copied."""
    metas = []
    for p in map(Path, parts):
        problems = check_entry(p) if (p / META).is_file() else [f"{META} is missing"]
        if problems:
            raise DamagedEntry(p, problems)
        meta = json.loads((p / META).read_text())
        if "part" not in meta:
            raise UserError(f"{p}: a whole store, not one part of a sharded store")
        metas.append((p, meta))
    if not metas:
        raise UserError("join_parts: no parts given")
    first = metas[0][1]
    for p, meta in metas[1:]:
        differ = [k for k in _SAME_IN_EVERY_PART if meta.get(k) != first.get(k)]
        if meta["part"]["whole"] != first["part"]["whole"]:
            differ.append("the whole store's name")
        if differ:
            raise UserError(
                f"{p}: not a part of the same store as {metas[0][0]} ({', '.join(differ)} differ)"
            )
    n_eps, n_rows = len(first["episode_keys"]), int(first["n_rows"])
    at_episode, at_row = 0, 0
    for p, meta in metas:
        (a, b), (lo, hi) = meta["part"]["episodes"], meta["part"]["rows"]
        if a != at_episode or lo != at_row:
            raise UserError(
                f"{p}: episodes {a}-{b} (rows {lo}-{hi}) do not follow the part "
                f"before it (which ends at episode {at_episode}, row {at_row})"
            )
        at_episode, at_row = b, hi
    if at_episode != n_eps or at_row != n_rows:
        raise UserError(f"parts cover episodes 0-{at_episode} of {n_eps}: a part is missing")
    root = Path(cache_dir) / first["part"]["whole"]
    with contextlib.suppress(DamagedEntry):  # rebuilt below, under the lock
        if _is_complete(root):
            return root
    make_dir(root)
    with _locked(root):
        if _sound_or_cleared(root):
            return root
        _clear(root)
        remove_stale_partials(root)
        tmp = root / f"{partial_prefix(VECTORS)}tmp.partial"
        try:
            with disk_full_as_user_error(root / VECTORS):
                _preallocate(tmp, n_rows, int(first["dim"]))
                checksum = _copy_parts(tmp, [p for p, _ in metas])
            os.replace(tmp, root / VECTORS)
        finally:
            tmp.unlink(missing_ok=True)
        _fsync_dir(root)
        meta = {k: v for k, v in first.items() if k != "part"}
        data = _json_bytes(root / META, meta)
        with disk_full_as_user_error(root / MANIFEST):
            write_manifest(root, [], pending={META: data}, known={VECTORS: checksum})
        _write_json(root / META, meta, data)
    return root


def _copy_parts(dest: Path, parts: Sequence[Path], block: int = 1 << 24) -> tuple[int, str]:
    """Copy every part's vectors after `dest`'s header, each part's bytes hashed on the
    way and compared with its checksums.json; returns `dest`'s (size, blake2b)."""
    header = _data_offset(dest)
    whole = hashlib.blake2b(digest_size=16)
    with open(dest, "r+b") as out:
        whole.update(out.read(header))
        for p in parts:
            src = p / VECTORS
            own = hashlib.blake2b(digest_size=16)
            with open(src, "rb") as f:
                own.update(f.read(_data_offset(src)))
                while chunk := f.read(block):
                    own.update(chunk)
                    whole.update(chunk)
                    out.write(chunk)
            doc = read_manifest(p)
            want = doc["files"].get(VECTORS, {}).get("blake2b") if isinstance(doc, dict) else None
            if own.hexdigest() != want:
                raise DamagedEntry(p, [f"{VECTORS} does not match its checksum"])
        out.flush()
        os.fsync(out.fileno())
    return dest.stat().st_size, whole.hexdigest()
