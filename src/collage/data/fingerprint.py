"""Content fingerprints of exactly the streams a result depends on.

`fingerprint(dataset, streams=..., cameras=...)` hashes, for every episode, its key and
length and the named streams only: a language embedding depends on the instructions, a
visual one on the RGB frames of its cameras, so a broken depth stream or a missing camera
changes (and breaks) nothing else. Every byte of a selected stream counts:

- numeric arrays (actions, end-effector, low-dim, rewards, dones, camera matrices) are
  hashed as the values the reader returns (they are small and already in memory);
- pixel streams are hashed as the bytes the file stores for them, without decoding:
  the HDF5 chunks of the dataset (compressed as stored), the JPEG/PNG bytes of an RLDS
  record, the whole video file of a LeRobot camera. The reader's settings that turn
  those bytes into frames (orientation, timestamps, which frames of a shared video) are
  hashed beside them.

Hashing stored bytes reads the file once (no decoding, far cheaper than embedding), and
the result is remembered per (file, device, inode, size, ctime, mtime) in memory and in a
small SQLite file (`COLLAGE_FINGERPRINT_CACHE`, default
`~/.cache/collage/fingerprints.sqlite3`; "off" keeps it in memory only),
so a second fingerprint of an unchanged file costs a `stat`. Any write to a file changes
its size or mtime; a file whose mtime is within `RACY_SECONDS` of now is never remembered
(it could change again within the clock's resolution), as git does for its index.

Two files with the same content stored differently (another compression) get different
fingerprints: a cache miss, never a stale hit.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import sqlite3
import threading
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from collage.errors import UserError


class Episode(Protocol):
    """What a fingerprint reads of an episode (`collage.data.episode.Episode`, which builds
    on this module: named by what is read so this module does not import it back); the
    streams it hashes beyond these (actions, ee_pos, rewards, dones and each camera's) are
    read by name (`getattr`)."""

    key: str
    instruction: str
    low_dim: dict[str, Any]
    cameras: dict[str, Any]

    def __len__(self) -> int: ...


log = logging.getLogger(__name__)

FORMAT = "collage-fingerprint/2"
EPISODE_STREAMS = ("instruction", "actions", "ee_pos", "low_dim", "rewards", "dones")
CAMERA_STREAMS = ("rgb", "depth", "segmentation", "intrinsics", "extrinsics")
ALL_STREAMS = EPISODE_STREAMS + CAMERA_STREAMS
RACY_SECONDS = 2.0
_READ_BLOCK = 1 << 22


@dataclass(frozen=True)
class StoredBytes:
    """Where the stored bytes of a lazily read stream are, to hash them without decoding.

    kind: "hdf5" (the dataset `ident` inside HDF5 `file`), "ranges" (`ranges` of `file`,
    each (offset, length)) or "file" (the whole file). `ident` names the stream within
    the file (it keys the memo). `params`: how the reader turns those bytes into values
    (orientation, timestamps, ...); hashed with them.
    """

    kind: str
    file: str
    ident: str = ""
    ranges: tuple[tuple[int, int], ...] = ()
    params: str = ""


def parse_streams(streams: Iterable[str] | None) -> tuple[str, ...]:
    """Checked, sorted stream names (None: all). `low_dim/<name>` selects one low-dim key."""
    if streams is None:
        return tuple(sorted(ALL_STREAMS))
    out = set()
    for s in streams:
        if s not in ALL_STREAMS and not s.startswith("low_dim/"):
            raise ValueError(
                f"unknown stream {s!r} (known: {', '.join(ALL_STREAMS)}, low_dim/<name>)"
            )
        out.add(s)
    return tuple(sorted(out))


# --------------------------------------------------------------------------- memo


class _Memo:
    """Digests of stored bytes by (file identity, stream): in memory and in SQLite."""

    def __init__(self) -> None:
        self._mem: dict[tuple[Any, ...], str] = {}
        self._lock = threading.Lock()
        self._db: sqlite3.Connection | None = None
        self._db_path: str | None = None
        self._db_failed = False

    def _path(self) -> str:
        env = os.environ.get("COLLAGE_FINGERPRINT_CACHE")
        if env is not None:
            return env
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        return os.path.join(base, "collage", "fingerprints.sqlite3")

    def _conn(self) -> sqlite3.Connection | None:
        path = self._path()
        if path in ("", "off"):
            return None
        if self._db is not None and self._db_path == path:
            return self._db
        if self._db_failed and self._db_path == path:
            return None
        self._db_path = path
        try:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            db = sqlite3.connect(path, timeout=30, check_same_thread=False)
            db.execute("CREATE TABLE IF NOT EXISTS digest (key TEXT PRIMARY KEY, value TEXT)")
            db.commit()
        except (OSError, sqlite3.Error) as err:
            log.debug("fingerprint memo %s unavailable (%s); in memory only", path, err)
            self._db_failed = True
            return None
        self._db = db
        return db

    def get(self, key: tuple[Any, ...]) -> str | None:
        with self._lock:
            if key in self._mem:
                return self._mem[key]
            db = self._conn()
            if db is None:
                return None
            try:
                row = db.execute("SELECT value FROM digest WHERE key = ?", (repr(key),)).fetchone()
            except sqlite3.Error:
                return None
            if row:
                self._mem[key] = row[0]
            return row[0] if row else None

    def put(self, key: tuple[Any, ...], value: str) -> None:
        with self._lock:
            self._mem[key] = value
            db = self._conn()
            if db is None:
                return
            try:
                db.execute("INSERT OR REPLACE INTO digest VALUES (?, ?)", (repr(key), value))
                db.commit()
            except sqlite3.Error as err:  # a busy or read-only memo only costs speed
                log.debug("fingerprint memo not updated (%s)", err)

    def clear(self) -> None:
        with self._lock:
            self._mem.clear()


MEMO = _Memo()
STATS = {"hashed_bytes": 0, "memo_hits": 0}  # for tests and the benchmark


def _file_key(path: str) -> tuple[Any, ...] | None:
    """(path, dev, inode, size, ctime, mtime) of a file, or None if it is missing.

    ctime too: an edit whose mtime was put back (`touch -r`) still changes the ctime.
    """
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return None
    except OSError as err:
        raise UserError(f"{path}: cannot read ({err.strerror})") from None
    return (os.path.abspath(path), st.st_dev, st.st_ino, st.st_size, st.st_ctime_ns, st.st_mtime_ns)


def stored_digest(ref: StoredBytes) -> str:
    """Hex digest of the stored bytes `ref` points at (memoised by file identity)."""
    fkey = _file_key(ref.file)
    if fkey is None:
        return "missing"  # a missing file is a state too: it changes when the file appears
    ranges_id = hashlib.blake2b(repr(ref.ranges).encode(), digest_size=8).hexdigest()
    key = (FORMAT, *fkey, ref.kind, ref.ident, ranges_id)
    racy = time.time_ns() - fkey[-1] < RACY_SECONDS * 1e9
    if not racy and (hit := MEMO.get(key)) is not None:
        STATS["memo_hits"] += 1
        return hit
    h = hashlib.blake2b(digest_size=16)
    if ref.kind == "hdf5":
        _hash_hdf5(h, ref.file, ref.ident)
    elif ref.kind == "ranges":
        _hash_ranges(h, ref.file, ref.ranges)
    elif ref.kind == "file":
        _hash_ranges(h, ref.file, ((0, fkey[3]),))
    else:
        raise ValueError(f"unknown stored-bytes kind {ref.kind!r}")
    digest = h.hexdigest()
    if not racy:
        MEMO.put(key, digest)
    return digest


def _hash_ranges(h: Any, path: str, ranges: Sequence[tuple[int, int]]) -> None:
    try:
        with open(path, "rb") as f:
            for offset, length in ranges:
                f.seek(offset)
                left = length
                while left > 0:
                    block = f.read(min(left, _READ_BLOCK))
                    if not block:
                        h.update(b"<short>")
                        break
                    h.update(block)
                    STATS["hashed_bytes"] += len(block)
                    left -= len(block)
    except OSError as err:
        raise UserError(f"{path}: cannot read ({err.strerror or err})") from None


def _hash_hdf5(h: Any, path: str, name: str) -> None:
    """The stored chunks (or contiguous bytes) of one HDF5 dataset, plus its filters."""
    import h5py

    try:
        with h5py.File(path, "r") as f:
            dsid = f[name].id
            dcpl = dsid.get_create_plist()
            layout = dcpl.get_layout()
            h.update(f"{dsid.shape}|{dsid.dtype.str}|{layout}".encode())
            if layout == h5py.h5d.CHUNKED:
                h.update(
                    repr([dcpl.get_filter(i)[:3] for i in range(dcpl.get_nfilters())]).encode()
                )
                chunks: list[tuple[int, int, Any, int]] = []
                dsid.chunk_iter(
                    lambda c: chunks.append((c.byte_offset, c.size, c.chunk_offset, c.filter_mask))
                )
                chunks.sort()
                ranges = []
                for byte_offset, size, chunk_offset, mask in chunks:
                    h.update(f"{chunk_offset}|{mask}|{size}".encode())
                    ranges.append((byte_offset, size))
                _hash_ranges(h, path, ranges)
                return
            if layout == h5py.h5d.CONTIGUOUS and dsid.get_offset() is not None:
                _hash_ranges(h, path, ((dsid.get_offset(), dsid.get_storage_size()),))
                return
            # Compact, virtual or not yet allocated: the values themselves.
            data = f[name][()]
            h.update(np.ascontiguousarray(data).tobytes())
            STATS["hashed_bytes"] += int(np.asarray(data).nbytes)
    except (OSError, KeyError, ValueError) as err:
        raise UserError(f"{path}: cannot read {name} (corrupt or truncated?): {err}") from None


# --------------------------------------------------------------------------- hashing


def _hash_values(h: Any, arr: Any) -> None:
    a = np.ascontiguousarray(np.asarray(arr))
    h.update(f"{a.shape}|{a.dtype.str}|".encode())
    h.update(a.tobytes())


def _hash_stream(h: Any, stream: Any) -> None:
    """A camera stream: stored bytes when the reader says where they are, else values."""
    ref = getattr(stream, "stored", None)
    h.update(f"{tuple(stream.shape)}|{np.dtype(stream.dtype).str}|".encode())
    if isinstance(ref, StoredBytes):
        h.update(f"{ref.kind}|{ref.ident}|{ref.params}|".encode())
        h.update(stored_digest(ref).encode())
        return
    # In-memory or unlocated stream: every frame's values (never a sample of them).
    n = int(stream.shape[0]) if stream.shape else 0
    for start in range(0, max(n, 1), 256):
        _hash_values(h, stream[slice(start, min(n, start + 256))])


def episode_digest(
    ep: Episode, streams: Iterable[str] | None = None, cameras: Sequence[str] | None = None
) -> str:
    """Hex digest of episode `ep`'s key, length and the selected streams."""
    selected = parse_streams(streams)
    h = hashlib.blake2b(digest_size=16)
    h.update(f"{FORMAT}|{ep.key}|{len(ep)}|".encode())
    for s in selected:
        h.update(f"\0{s}\0".encode())
        if s == "instruction":
            h.update(ep.instruction.encode())
        elif s in ("actions", "ee_pos"):
            _hash_values(h, getattr(ep, s))
        elif s in ("rewards", "dones"):
            value = getattr(ep, s, None)
            if value is None:
                h.update(b"<absent>")
            else:
                _hash_values(h, value)
        elif s == "low_dim":
            for name in sorted(ep.low_dim):
                h.update(name.encode() + b"\0")
                _hash_values(h, ep.low_dim[name])
        elif s.startswith("low_dim/"):
            name = s.split("/", 1)[1]
            if name in ep.low_dim:
                _hash_values(h, ep.low_dim[name])
            else:
                h.update(b"<absent>")
    camera_streams = [s for s in selected if s in CAMERA_STREAMS]
    if camera_streams:
        names = sorted(ep.cameras) if cameras is None else list(cameras)
        for cam_name in names:
            h.update(f"\0camera\0{cam_name}\0".encode())
            cam = ep.cameras.get(cam_name)
            if cam is None:
                h.update(b"<absent>")
                continue
            for s in camera_streams:
                value = getattr(cam, s)
                h.update(f"{s}\0".encode())
                if value is None:
                    h.update(b"<absent>")
                elif s in ("intrinsics", "extrinsics"):
                    _hash_values(h, value)
                else:
                    _hash_stream(h, value)
    return h.hexdigest()


def fingerprint(
    dataset: Sequence[Episode],
    *,
    streams: Iterable[str] | None = None,
    cameras: Sequence[str] | None = None,
    progress: bool = False,
) -> str:
    """Content fingerprint of `dataset` restricted to `streams` (None: all) of `cameras`
    (None: every camera an episode has). Changes whenever any byte of a selected stream,
    an episode key or length, or the episode count changes."""
    from collage.progress import bar as progress_bar

    selected = parse_streams(streams)
    h = hashlib.blake2b(digest_size=16)
    h.update(f"{FORMAT}|{len(dataset)}|{selected}".encode())  # cameras: per episode
    bar = progress_bar(
        total=len(dataset), desc="fingerprint", unit="ep", leave=False, disable=not progress
    )
    with contextlib.closing(bar):
        for ep in dataset:
            h.update(episode_digest(ep, selected, cameras).encode())
            bar.update(1)
    return h.hexdigest()
