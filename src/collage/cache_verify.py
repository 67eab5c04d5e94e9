"""`collage cache verify`: every cache entry under a folder against its checksums.

This module sits above both stores (collage.experiment.store, collage.features.store),
which build on collage.integrity's primitives; it knows each kind of entry and its own
cheap checks, so integrity.py needs neither store.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from collage.experiment.store import check_stage_entry, is_stage_entry
from collage.features.store import check_entry, is_entry
from collage.integrity import MANIFEST, Problem, check_hashes, check_on_open, read_manifest


@dataclass(frozen=True)
class EntryKind:
    """A kind of cache entry: how to recognise one, and its cheap checks."""

    name: str
    detect: Callable[[Path], bool]
    check: Callable[[Path], list[str]]


ENTRY_KINDS: list[EntryKind] = [
    EntryKind("stage", is_stage_entry, check_stage_entry),
    EntryKind("embedding store", is_entry, check_entry),
]


def _kinds() -> list[EntryKind]:
    return list(ENTRY_KINDS)


def verify_entry(folder: str | os.PathLike[str], *, deep: bool = True) -> list[Problem]:
    """Problems of the one entry `folder` (empty: it is sound). `deep`: every file's
    checksum; otherwise what a lookup checks (`check_on_open`). An entry without its
    manifest is damaged: its bytes cannot be checked."""
    folder = Path(folder)
    kind = next((k for k in _kinds() if k.detect(folder)), None)
    what = (kind.check(folder) if kind else []) + (
        check_hashes(folder) if deep else check_on_open(folder)
    )
    if read_manifest(folder) is None:
        what.append(f"{MANIFEST} is missing")
    name = kind.name if kind else "entry"
    return [Problem(str(folder), w, name) for w in dict.fromkeys(what)]


def verify_tree(
    path: str | os.PathLike[str], *, deep: bool = True
) -> tuple[list[Path], list[Problem]]:
    """Every entry under `path` (or `path` itself): (entries found, their problems).

    Hidden folders (work in progress, `.partial`s) are skipped: they are not entries yet.
    """
    root = Path(path)
    kinds = _kinds()
    entries: list[Path] = []
    for dirpath, dirnames, filenames in os.walk(root):
        here = Path(dirpath)
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        if MANIFEST in filenames or any(k.detect(here) for k in kinds):
            entries.append(here)
            dirnames[:] = []  # an entry's subfolders belong to it
    problems = [p for e in entries for p in verify_entry(e, deep=deep)]
    return entries, problems
