"""`open_dataset`: look at a path, pick the reader, return a lazy `Dataset`."""

from __future__ import annotations

import dataclasses
import logging
import os
import stat
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

from collage.data import lfs
from collage.data.episode import Dataset, Episode
from collage.data.lazy import EpisodeInfo, LazyEpisodes
from collage.data.options import ReaderOptions, parse_ranges
from collage.errors import UserError

log = logging.getLogger(__name__)
T = TypeVar("T")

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


def _kind_of(path: Path) -> str:
    """What a non-regular, non-folder path is, in words."""
    mode = path.stat().st_mode
    for test, name in (
        (stat.S_ISFIFO, "FIFO"),
        (stat.S_ISCHR, "character device"),
        (stat.S_ISBLK, "block device"),
        (stat.S_ISSOCK, "socket"),
    ):
        if test(mode):
            return name
    return "special file"


def detect_format(path: Path) -> str:
    """One of "robomimic-hdf5", "lerobot", "rlds"; a `UserError` when none fits.

    A folder holding more than one kind (HDF5 files beside RLDS shards, say) is refused,
    naming what it found: reading only one kind would silently drop the other.
    """
    if not path.exists():
        raise UserError(f"{path}: no such file or directory")
    if not path.is_file() and not path.is_dir():
        # A FIFO, a device (/dev/zero), a socket: reading one would block or never end.
        raise UserError(
            f"{path}: not a dataset (a {_kind_of(path)}, not a regular file or a folder)"
        )
    if path.is_file():
        if lfs.is_pointer(path):
            raise UserError(f"{path}: {lfs.HINT}")
        if _is_hdf5(path):
            return "robomimic-hdf5"
        if path.suffix.lower() in (".hdf5", ".h5", ".he5"):
            raise UserError(f"{path}: not a readable HDF5 file (corrupt or truncated?)")
        raise UserError(
            f"{path}: unknown dataset format (expected an HDF5 file, or a LeRobot or RLDS folder)"
        )
    try:
        found = _kinds_found(path)
    except OSError as err:  # an unreadable folder (permissions), a vanished mount
        raise UserError(f"{path}: cannot read the folder: {err.strerror or err}") from None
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
        raise UserError(
            f"{path}: has *.tfrecord* shards but no features.json (the TFDS feature "
            "spec is needed to read them)"
        )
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
        if isinstance(overrides.get("episodes"), str):  # "0-2,7", as --episodes takes it
            overrides["episodes"] = parse_ranges(overrides["episodes"]) or None
        opts = dataclasses.replace(opts, **overrides)
    fmt = detect_format(path)
    log.debug("%s: detected format %s", path, fmt)
    if fmt == "robomimic-hdf5":
        from collage.data.hdf5_reader import open_hdf5

        ds = open_hdf5(path, opts)
    elif fmt == "lerobot":
        from collage.data.lerobot_reader import open_lerobot

        ds = open_lerobot(path, opts)
    else:
        from collage.data.rlds_reader import open_rlds

        ds = open_rlds(path, opts)
    return rename_cameras(ds, dict(opts.camera_map)) if opts.camera_map else ds


def rename_cameras(ds: Dataset, names: dict[str, str]) -> Dataset:
    """`ds` with its cameras renamed, `names` mapping the new name to the dataset's (the
    readers checked that every source camera exists): the one place `camera_map` is
    applied, so retrieval, the policy and every check see the same names."""
    episodes = _Renamed(ds, {old: name for name, old in names.items()})
    meta = {**ds.meta, "index": episodes, "camera_map": dict(names)}
    if "missing_cameras" in meta:  # LeRobot: cameras with absent video files
        meta["missing_cameras"] = sorted(episodes.name(c) for c in meta["missing_cameras"])
    return Dataset(episodes, path=ds.path, format=ds.format, meta=meta)


class _Renamed(LazyEpisodes[int]):
    """The episodes of `ds` with cameras renamed (`new`: dataset name -> run name); its
    `records` stay the reader's (LIBERO replay reads them)."""

    def __init__(self, ds: Dataset, new: dict[str, str]) -> None:
        super().__init__(range(len(ds)), self._renamed, self._info)
        self._ds = ds
        self._new = new
        self._index = ds.meta.get("index")

    def name(self, camera: str) -> str:
        return self._new.get(camera, camera)

    def _cameras(self, cameras: Mapping[str, T]) -> dict[str, T]:
        return {self.name(k): v for k, v in cameras.items()}

    def _renamed(self, i: int) -> Episode:
        ep = self._ds[i]
        return dataclasses.replace(ep, cameras=self._cameras(ep.cameras))

    def _info(self, i: int) -> EpisodeInfo:
        index = self._index
        info = index.info(i) if isinstance(index, LazyEpisodes) else EpisodeInfo.of(self._ds[i])
        return dataclasses.replace(
            info,
            cameras=self._cameras(info.cameras),
            missing_cameras=tuple(map(self.name, info.missing_cameras)),
        )

    @property
    def records(self) -> Sequence[Any]:
        index = self._index
        return index.records if isinstance(index, LazyEpisodes) else self._records
