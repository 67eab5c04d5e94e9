"""Checksums for cache entries, and `verify_tree`, which checks every entry under a folder.

A cache entry (an embedding store folder, a stage-cache folder, ...) records at commit,
before its completion mark, a `checksums.json`:

    {"format": "collage-checksums/1", "algorithm": "blake2b-128",
     "files": {"vectors.npy": {"size": 123, "mtime_ns": 17..., "blake2b": "..."}, ...}}

(paths relative to the entry, `/`-separated). Opening an entry (`check_on_open`) checks
every listed file's size, re-hashes every small file (JSON, small tables: cheap, and a
one-digit edit keeps the size) and every file whose mtime differs from the one recorded
(an edit in place), plus the kind's own checks (such as a parseable meta.json). A large
file whose mtime is unchanged is not re-read, so a lookup of gigabytes of vectors costs a
few `stat`s. Files recorded without an mtime (entries committed before mtimes were
recorded, and completion marks, which are written after their manifest) are checked by
size, and by hash when small. `collage cache verify PATH` re-hashes every file
(`verify_tree`). A kind of entry registers a detector and a cheap check in `ENTRY_KINDS`;
any folder holding a `checksums.json` is verified by its manifest alone.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from collage.atomic import dumps_json, partial_prefix

MANIFEST = "checksums.json"
FORMAT = "collage-checksums/1"
ALGORITHM = "blake2b-128"
_BLOCK = 1 << 22
# Files up to this size are re-hashed on every lookup (the JSON records, small tables).
SMALL_BYTES = 4 << 20


@dataclass(frozen=True)
class Problem:
    """One thing wrong with a cache entry: the entry's folder and what is wrong."""

    entry: str
    what: str
    kind: str = ""

    def __str__(self) -> str:
        return f"{self.entry}: {self.what}"


def hash_file(path: str | os.PathLike[str]) -> str:
    h = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as f:
        while block := f.read(_BLOCK):
            h.update(block)
    return h.hexdigest()


def manifest_of(
    folder: Path,
    names: Iterable[str],
    pending: Mapping[str, bytes] | None = None,
    known: Mapping[str, tuple[int, str]] | None = None,
) -> dict[str, Any]:
    """The manifest of files `names` in `folder` (hashed now); `pending` gives files not
    yet written (name -> the exact bytes they will hold), such as the completion mark
    itself; `known` gives (size, blake2b) already computed while writing."""
    files: dict[str, Any] = {}
    for name in names:
        p = folder / name
        st = p.stat()
        files[name] = {"size": st.st_size, "mtime_ns": st.st_mtime_ns, "blake2b": hash_file(p)}
    for name, (size, digest) in (known or {}).items():
        files[name] = {
            "size": size,
            "mtime_ns": (folder / name).stat().st_mtime_ns,
            "blake2b": digest,
        }
    for name, data in (pending or {}).items():
        files[name] = {
            "size": len(data),
            "blake2b": hashlib.blake2b(data, digest_size=16).hexdigest(),
        }
    return {"format": FORMAT, "algorithm": ALGORITHM, "files": dict(sorted(files.items()))}


def write_manifest(
    folder: str | os.PathLike[str],
    names: Iterable[str],
    pending: Mapping[str, bytes] | None = None,
    known: Mapping[str, tuple[int, str]] | None = None,
) -> Path:
    """Write `checksums.json` for `names`, `pending` and `known` (see `manifest_of`) into
    `folder`, durably. Call it before writing the entry's completion mark."""
    folder = Path(folder)
    text = (
        dumps_json(
            manifest_of(folder, names, pending, known), what=str(folder / MANIFEST), indent=1
        )
        + "\n"
    )
    tmp = folder / f"{partial_prefix(MANIFEST)}tmp.partial"
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, folder / MANIFEST)
    return folder / MANIFEST


def read_manifest(folder: Path) -> dict[str, Any] | str | None:
    """The manifest, None when absent, or a string saying why it cannot be read."""
    p = folder / MANIFEST
    if not p.is_file():
        return None
    try:
        doc = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        return f"{MANIFEST} is not readable JSON ({err})"
    if (
        not isinstance(doc, dict)
        or doc.get("format") != FORMAT
        or not isinstance(doc.get("files"), dict)
    ):
        return f"{MANIFEST} is not a {FORMAT} manifest"
    return doc


def check_sizes(folder: Path) -> list[str]:
    """Cheap: every file the manifest lists exists with its recorded size."""
    doc = read_manifest(folder)
    if doc is None:
        return []
    if isinstance(doc, str):
        return [doc]
    out = []
    for name, entry in doc["files"].items():
        p = folder / name
        if not p.is_file():
            out.append(f"{name} is missing")
        elif p.stat().st_size != entry.get("size"):
            out.append(f"{name} has {p.stat().st_size} bytes, {entry.get('size')} recorded")
    return out


def _mismatch(name: str) -> str:
    return f"{name} does not match its checksum (changed or corrupt)"


def check_on_open(folder: Path) -> list[str]:
    """What every lookup checks: sizes, then the checksum of each small file and of each
    file whose mtime is not the one recorded (see the module's docstring)."""
    problems = check_sizes(folder)
    doc = read_manifest(folder)
    if problems or not isinstance(doc, dict):
        return problems
    for name, entry in doc["files"].items():
        p = folder / name
        st = p.stat()
        recorded = entry.get("mtime_ns")
        moved = isinstance(recorded, int) and recorded != st.st_mtime_ns
        if (st.st_size <= SMALL_BYTES or moved) and hash_file(p) != entry.get("blake2b"):
            problems.append(_mismatch(name))
    return problems


def check_hashes(folder: Path) -> list[str]:
    """Full: sizes, then every listed file's checksum."""
    problems = check_sizes(folder)
    doc = read_manifest(folder)
    if problems or not isinstance(doc, dict):
        return problems
    for name, entry in doc["files"].items():
        if hash_file(folder / name) != entry.get("blake2b"):
            problems.append(_mismatch(name))
    return problems
