"""LeRobot path templates (info.json's `data_path`, `video_path`): checked, filled, kept inside.

A template names the fields it may use (`{episode_index:06d}`); anything else is a
mistake in the metadata, said in one line before any file is looked for. Every path a
template gives must stay inside the dataset folder, after following symlinks: reading a
dataset reads that dataset, never a file elsewhere on the machine that a downloaded
`info.json` (or a symlink shipped with it) points at. The one exception is the Hugging
Face hub cache, whose snapshot folders hold symlinks into the repository's `blobs/`.
"""

from __future__ import annotations

import os
import re
import string
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

from collage.errors import UserError

SKIPPED_DIRS = frozenset({".git", ".cache", "__pycache__"})


def allowed_roots(root: Path) -> tuple[str, ...]:
    """The real folders a dataset's files may lie in: its own, and for a Hugging Face
    hub snapshot (`.../snapshots/<revision>`) the repository's `blobs/` its links reach."""
    real = os.path.realpath(root)
    parent = Path(real).parent
    if parent.name == "snapshots":
        return real, str(parent.parent / "blobs")
    return (real,)


def _inside(real: str, roots: tuple[str, ...]) -> bool:
    return any(real == r or real.startswith(r.rstrip(os.sep) + os.sep) for r in roots)


@dataclass
class Template:
    """One path template: `name` (data_path, video_path) as `where` (a file, an option) has
    it; `fill` gives a path under `root` or raises a `UserError` naming both."""

    name: str
    text: str
    where: str
    root: Path
    fields: frozenset[str]
    roots: tuple[str, ...] = ()
    _checked: dict[str, Path] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        if not isinstance(self.text, str) or not self.text.strip():
            raise UserError(f"{self.where}: {self.name} is {self.text!r}, not a path template")
        self.roots = self.roots or allowed_roots(self.root)
        try:
            parsed = list(string.Formatter().parse(self.text))
        except ValueError as err:
            raise UserError(f"{self.where}: {self.name} template {self.text!r}: {err}") from None
        for _, name, _, _ in parsed:
            if name is not None and name not in self.fields:
                raise UserError(
                    f"{self.where}: {self.name} template {self.text!r} has an unknown field "
                    f"{{{name}}} (known: {', '.join(sorted(self.fields))})"
                )

    def fill(self, **values: object) -> Path:
        try:
            rel = self.text.format(**values)
        except (KeyError, IndexError, ValueError, TypeError) as err:
            raise UserError(
                f"{self.where}: {self.name} template {self.text!r} cannot be filled "
                f"with {values}: {err}"
            ) from None
        if rel not in self._checked:
            self._checked[rel] = self._inside(rel)
        return self._checked[rel]

    def _inside(self, rel: str) -> Path:
        path = Path(rel)
        if path.is_absolute() or ".." in path.parts:
            raise UserError(
                f"{self.where}: {self.name} template {self.text!r} gives {rel!r}, outside "
                f"the dataset folder {self.root} (absolute or with ..): paths stay inside it"
            )
        full = self.root / path
        real = os.path.realpath(full)
        if not _inside(real, self.roots):
            raise UserError(
                f"{self.where}: {self.name} template {self.text!r} gives {rel!r}, a symlink "
                f"to {real}, outside the dataset folder {self.root}: copy the file in instead"
            )
        return full


def _shape_of(rel: Path) -> tuple[str, ...]:
    """A relative path with its numbers blanked: `data/chunk-001/episode_000001.parquet`
    and `data/chunk-000/episode_000001.parquet` match, another camera's folder does not."""
    return (*(re.sub(r"\d+", "#", part) for part in rel.parent.parts), rel.name)


def found_elsewhere(root: Path, missing: Iterable[str], *, limit: int = 3) -> str | None:
    """Where files like the `missing` ones lie under `root` (the same name, in folders
    that differ only in their numbers, such as the chunk), as one clause, else None: a
    wrong template misses files that exist."""
    wanted = set()
    for m in missing:
        try:
            wanted.add(_shape_of(Path(m).relative_to(root)))
        except ValueError:
            continue
    if not wanted:
        return None
    names = {w[-1] for w in wanted}
    found: list[str] = []
    total = 0
    for folder, dirs, files in os.walk(root):
        dirs[:] = sorted(d for d in dirs if d not in SKIPPED_DIRS)
        for name in sorted(files):
            if name not in names:
                continue
            rel = (Path(folder) / name).relative_to(root)
            if _shape_of(rel) in wanted:
                total += 1
                if len(found) < limit:
                    found.append(rel.as_posix())
    if not found:
        return None
    more = f" and {total - len(found)} more" if total > len(found) else ""
    return f"files of those names lie elsewhere in the dataset: {', '.join(found)}{more}"
