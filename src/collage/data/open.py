"""`open_dataset`: look at a path, pick the reader, return a lazy `Dataset`."""

from __future__ import annotations

import dataclasses
import logging
import os
from pathlib import Path
from typing import Any

from collage.data.episode import Dataset
from collage.data.options import ReaderOptions
from collage.errors import UserError

log = logging.getLogger(__name__)

HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"


def _is_hdf5(path: Path) -> bool:
    try:
        with open(path, "rb") as f:
            head = f.read(8)
    except OSError:
        return False
    return head == HDF5_MAGIC


def _is_tfrecord_dir(path: Path) -> bool:
    return any(".tfrecord" in p.name for p in path.iterdir() if p.is_file()) and (
        (path / "features.json").exists() or (path / "dataset_info.json").exists()
    )


def _kinds_found(path: Path) -> dict[str, list[str]]:
    """Dataset files of each kind in the folder `path` (names, for messages)."""
    from collage.data.hdf5_reader import HDF5_SUFFIXES, hdf5_files

    top = [p for p in path.iterdir() if p.is_file()]
    found: dict[str, list[str]] = {}
    if (path / "meta" / "info.json").is_file():
        found["LeRobot"] = ["meta/info.json"]
    shards = sorted(p.name for p in top if ".tfrecord" in p.name)
    if shards:
        found["RLDS shards"] = shards
    if "LeRobot" in found:  # never walk a LeRobot folder's thousands of videos
        h5 = sorted(p.name for p in top if p.suffix.lower() in HDF5_SUFFIXES)
    else:
        h5 = [p.relative_to(path).as_posix() for p in hdf5_files(path)]
    if h5:
        found["HDF5 files"] = h5
    return found


def _describe_kinds(found: dict[str, list[str]]) -> str:
    parts = []
    for kind, names in found.items():
        shown = ", ".join(names[:3]) + (f", ... ({len(names)} in all)" if len(names) > 3 else "")
        parts.append(f"{kind} ({shown})")
    return " and ".join(parts)


def detect_format(path: Path) -> str:
    """One of "robomimic-hdf5", "lerobot", "rlds"; a `UserError` when none fits.

    A folder holding more than one kind (HDF5 files beside RLDS shards, say) is refused,
    naming what it found: reading only one kind would silently drop the other.
    """
    if not path.exists():
        raise UserError(f"{path}: no such file or directory")
    if path.is_file():
        if _is_hdf5(path):
            return "robomimic-hdf5"
        if path.suffix.lower() in (".hdf5", ".h5", ".he5"):
            raise UserError(f"{path}: not a readable HDF5 file (corrupt or truncated?)")
        raise UserError(
            f"{path}: unknown dataset format (expected an HDF5 file, or a LeRobot or RLDS folder)"
        )
    found = _kinds_found(path)
    if len(found) > 1:
        raise UserError(
            f"{path}: holds more than one kind of dataset: {_describe_kinds(found)}; "
            "put each kind in its own folder and pass them separately"
        )
    if "LeRobot" in found:
        return "lerobot"
    if _is_tfrecord_dir(path):
        return "rlds"
    if "HDF5 files" in found:
        return "robomimic-hdf5"
    if "RLDS shards" in found:
        raise UserError(f"{path}: has *.tfrecord* shards but no features.json (the TFDS feature "
                        "spec is needed to read them)")
    raise UserError(
        f"{path}: not a dataset (no HDF5 files, no meta/info.json, no *.tfrecord* shards "
        "with features.json)"
    )


def open_dataset(
    path: str | os.PathLike[str], options: ReaderOptions | None = None, **overrides: Any
) -> Dataset:
    """Open a dataset of any supported layout; pixels stay on disk until indexed.

    Layouts: a robomimic/LIBERO HDF5 file or a folder of them (the project's own files
    included), a LeRobot v2.x/v3.0 folder (meta/info.json), an RLDS/TFDS folder
    (*.tfrecord* shards + features.json). `overrides` are `ReaderOptions` fields, e.g.
    `open_dataset(p, image_orientation="rotate-180", cameras=("agentview",))`.
    """
    path = Path(path).expanduser()
    opts = options or ReaderOptions()
    if overrides:
        fields = {f.name for f in dataclasses.fields(ReaderOptions)}
        unknown = sorted(set(overrides) - fields)
        if unknown:
            raise UserError(
                f"open_dataset: unknown option(s) {', '.join(unknown)} "
                f"(known: {', '.join(sorted(fields))})"
            )
        opts = dataclasses.replace(opts, **overrides)
    fmt = detect_format(path)
    log.debug("%s: detected format %s", path, fmt)
    if fmt == "robomimic-hdf5":
        from collage.data.hdf5_reader import open_hdf5

        return open_hdf5(path, opts)
    if fmt == "lerobot":
        from collage.data.lerobot_reader import open_lerobot

        return open_lerobot(path, opts)
    from collage.data.rlds_reader import open_rlds

    return open_rlds(path, opts)
