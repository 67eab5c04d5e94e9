"""Which split of an RLDS/TFDS folder is read: never several merged without a word.

A TFDS folder holds one shard set per split (`<name>-<split>.tfrecord-XXXXX-of-YYYYY`),
and `dataset_info.json` declares the splits it was built with. Reading every shard would
mix validation episodes into training data; so the reader takes the one split there is,
else `train` with a note naming the others, else the split the user names.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path

from collage.data.lazy import warn_once
from collage.errors import UserError

DEFAULT = "train"
_SHARD = re.compile(r"^.+-(?P<split>[^-]+)\.tfrecord(-\d+-of-\d+)?$")


def shard_split(name: str) -> str:
    """`bridge_dataset-train.tfrecord-00000-of-00001` -> `train`; "" for a shard whose
    name does not follow TFDS's `<name>-<split>.tfrecord...`."""
    m = _SHARD.match(name)
    return m.group("split") if m else ""


def declared_splits(info_path: Path) -> list[str]:
    """The split names dataset_info.json declares (TFDS writes `splits: [{name: ...}]`);
    none when the file is absent or says nothing usable."""
    try:
        info = json.loads(info_path.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError):
        return []
    splits = info.get("splits") if isinstance(info, dict) else None
    if not isinstance(splits, list):
        return []
    return [s["name"] for s in splits if isinstance(s, dict) and isinstance(s.get("name"), str)]


@dataclass(frozen=True)
class Splits:
    """The folder's splits: `shards` per split found, `declared` by dataset_info.json."""

    shards: dict[str, list[Path]]
    declared: tuple[str, ...]

    @property
    def absent(self) -> list[str]:
        """Splits dataset_info.json declares that have no shard here."""
        return [s for s in self.declared if s not in self.shards]

    def counts(self) -> dict[str, int]:
        return {name: len(files) for name, files in sorted(self.shards.items())}

    def listed(self) -> str:
        text = ", ".join(f"{n or '(unnamed)'} ({k} shard(s))" for n, k in self.counts().items())
        if self.absent:
            text += f"; declared in dataset_info.json but absent: {', '.join(self.absent)}"
        return text


def find_splits(path: Path, shards: list[Path]) -> Splits:
    by_split: dict[str, list[Path]] = {}
    for shard in shards:
        by_split.setdefault(shard_split(shard.name), []).append(shard)
    return Splits(by_split, tuple(declared_splits(path / "dataset_info.json")))


def choose(path: Path, splits: Splits, wanted: str | None) -> str:
    """The split to read: `wanted` (one clear line when the folder lacks it), else the
    only one, else `train` with a note that the others exist and how to pick them."""
    names = sorted(splits.shards)
    if wanted is not None:
        if wanted in splits.shards:
            return wanted
        why = (
            "declared in dataset_info.json but no shard file holds it"
            if (wanted in splits.declared)
            else "no shard of that name"
        )
        raise UserError(f"{path}: split {wanted!r}: {why} (splits here: {splits.listed()})")
    if len(names) == 1:
        return names[0]
    if DEFAULT not in splits.shards:
        raise UserError(
            f"{path}: several splits and none is {DEFAULT!r} ({splits.listed()}): "
            "pick one with --split ([data].split in a config)"
        )
    others = [n or "(unnamed)" for n in names if n != DEFAULT]
    warn_once(
        f"{path}:splits",
        f"{path}: reading split {DEFAULT!r}; the folder also holds {', '.join(others)}: "
        "--split NAME reads another ([data].split in a config)",
    )
    return DEFAULT
