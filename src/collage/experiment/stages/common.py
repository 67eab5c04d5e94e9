"""What stages share: their output file names, JSON helpers, and datasets as folders.

A data stage's output folder holds `dataset.json`, which says how to open the dataset
(paths, reader options, which episodes), so the stages that read it get a path, never an
open object, and open it in whatever process they run in.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from collage.data.episode import Dataset, Episode
from collage.errors import UserError

DATASET = "dataset.json"
MATCHES = "matches.parquet"
RETRIEVED = "retrieved.hdf5"
SUMMARY = "summary.json"
SEGMENTS = "segments.json"
EMBED_INFO = "embeddings.json"
ENCODER_FILE = "encoder.pt"
REFERENCE = "reference.json"
WEIGHTS = "weights.json"
POLICY_DIR = "policy"
EVAL = "eval.json"
OFFLINE = "offline.json"
PREVIEW = "preview.npz"


def write_json(path: Path, obj: Any) -> None:
    """JSON written atomically; NaN or infinity is refused (it is not JSON)."""
    tmp = path.with_name(f".{path.name}.partial")
    tmp.write_text(json.dumps(obj, indent=1, sort_keys=True, allow_nan=False))
    os.replace(tmp, path)


def read_json(path: Path) -> Any:
    return json.loads(Path(path).read_text())


def finite(value: float, what: str) -> float:
    if not math.isfinite(value):
        raise UserError(f"{what} is {value} (not a finite number)")
    return float(value)


# --- datasets as folders -----------------------------------------------------------------


@dataclass(frozen=True)
class DatasetSpec:
    """How to open a data stage's dataset.

    paths: files or folders, absolute or relative to the stage folder (generated data
    lives inside it). reader: `ReaderOptions` fields (see `reader_options`). first: only
    the first `first`
    episodes of each path (0: all). name: how matches and errors refer to the dataset.
    """

    paths: tuple[str, ...]
    name: str
    reader: Mapping[str, Any] = field(default_factory=dict)
    first: int = 0
    # only these episodes (indices after `first`), in this order; empty: all
    select: tuple[int, ...] = ()
    # per path, `ReaderOptions` fields over `reader` (a config entry's selection,
    # cameras, camera_map); empty: `reader` for every path
    readers: tuple[Mapping[str, Any], ...] = ()


def write_dataset(work: Path, spec: DatasetSpec) -> None:
    write_json(work / DATASET, dataclasses.asdict(spec))


def open_data(folder: Path) -> Dataset:
    """The dataset a data stage describes."""
    from collage.data import open_dataset

    spec = read_spec(folder)
    options = reader_options(spec.reader)
    parts = []
    for i, p in enumerate(spec.paths):
        path = Path(p) if Path(p).is_absolute() else folder / p
        own = spec.readers[i] if spec.readers else {}
        ds = open_dataset(path, reader_options({**spec.reader, **own}) if own else options)
        parts.append(first_episodes(ds, spec.first) if spec.first else ds)
    out = concat_datasets(parts, spec.name)
    if spec.select:
        out = Dataset(
            [out[i] for i in spec.select], path=spec.name, format=out.format, meta=out.meta
        )
    out.path = spec.name
    # how pixels were read: a policy trained on them needs frames the same way up
    out.meta = {**out.meta, "image_orientation": options.image_orientation}
    return out


def reader_options(fields: Mapping[str, Any]) -> Any:
    """`ReaderOptions` from a spec's JSON fields (lists back to tuples)."""
    from collage.data.options import ReaderOptions

    return ReaderOptions(**{k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()})


def read_spec(folder: Path) -> DatasetSpec:
    raw = read_json(folder / DATASET)
    return DatasetSpec(
        tuple(raw["paths"]),
        raw["name"],
        raw.get("reader", {}),
        int(raw.get("first", 0)),
        tuple(int(i) for i in raw.get("select", ())),
        tuple(raw.get("readers", ())),
    )


def spec_seen_from(folder: Path) -> DatasetSpec:
    """The data stage's spec in `folder` with its relative paths made relative to a
    sibling stage entry (`<store>/<kind>/<key>`): the store keeps every kind's entries
    side by side, so the paths hold wherever the cache is, and no absolute cache path is
    written."""
    spec = read_spec(folder)
    rel = Path("..", "..", folder.parent.name, folder.name)
    paths = tuple(p if Path(p).is_absolute() else str(rel / p) for p in spec.paths)
    return dataclasses.replace(spec, paths=paths)


class _Concat(Sequence[Episode]):
    """Episodes of several datasets in order; keys prefixed by part so they stay unique."""

    def __init__(self, parts: Sequence[Dataset], prefixes: Sequence[str]) -> None:
        self._parts = list(parts)
        self._prefixes = list(prefixes)
        self._bounds = np.cumsum([0, *(len(p) for p in parts)])

    def __len__(self) -> int:
        return int(self._bounds[-1])

    def __getitem__(self, i: int) -> Episode:  # type: ignore[override]
        if not 0 <= i < len(self):
            raise IndexError(i)
        part = int(np.searchsorted(self._bounds, i, side="right") - 1)
        ep = self._parts[part][int(i - self._bounds[part])]
        return dataclasses.replace(ep, key=f"{self._prefixes[part]}{ep.key}")


def concat_datasets(parts: Sequence[Dataset], name: str) -> Dataset:
    """One dataset over several (a prior given as several paths)."""
    if len(parts) == 1:
        return parts[0]
    prefixes = [f"{i}:" for i in range(len(parts))]
    # each part's name and robot: an episode key's prefix says which part it is in
    parts_meta = [
        {
            "prefix": pre,
            "path": p.path,
            "name": str(p.meta.get("name") or ""),
            "embodiment": p.meta.get("embodiment", ""),
        }
        for pre, p in zip(prefixes, parts, strict=True)
    ]
    return Dataset(_Concat(parts, prefixes), path=name, format="concat", meta={"parts": parts_meta})


def dataset_parts(ds: Dataset) -> list[dict[str, str]]:
    """The datasets `ds` is made of (`concat_datasets`), each as {prefix, path, name,
    embodiment} (name: the reader's, an RLDS builder's; else ""): one, with no prefix, for
    a dataset of one path."""
    parts = ds.meta.get("parts")
    if isinstance(parts, list) and parts:
        return parts
    return [
        {"prefix": "", "path": ds.path, "name": "", "embodiment": ds.meta.get("embodiment", "")}
    ]


def first_episodes(ds: Dataset, n: int) -> Dataset:
    """The first `n` episodes (D_target is the first few demos of a task file)."""
    if len(ds) < n:
        raise UserError(f"{ds.path}: has {len(ds)} episodes, the config asks for {n} targets")
    return Dataset([ds[i] for i in range(n)], path=ds.path, format=ds.format, meta=ds.meta)
