"""Building blocks for lazy readers: an episode sequence built on access, handle caches."""

from __future__ import annotations

import logging
import os
from collections import OrderedDict
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

import numpy as np

from collage.data.episode import Dataset, Episode, Index

R = TypeVar("R")
H = TypeVar("H")
log = logging.getLogger("collage.data")
_warned: set[str] = set()


def warn_once(key: str, message: str) -> None:
    """Log `message` as a warning the first time `key` is seen in this process."""
    if key not in _warned:
        _warned.add(key)
        log.warning("%s", message)


def ee_pos_meta(sources: Iterable[tuple[str, bool]]) -> dict[str, Any]:
    """`Dataset.meta["ee_pos"]`: where the end-effector positions come from.

    `sources` gives (key, from_state) per episode; "from_state" means no end-effector key
    exists and ee_pos is the first three entries of that state (joint angles on a
    joint-space robot: segmentation then has no pauses to find).
    """
    seen = sorted(set(sources))
    return {"keys": [k for k, _ in seen], "from_state": any(f for _, f in seen)}


@dataclass(frozen=True)
class EpisodeInfo:
    """What an episode holds, known from a reader's index without reading arrays.

    Shapes are per step (actions (A,), low-dim (D,), camera rgb (H, W, 3)).
    """

    key: str
    length: int
    task: str
    actions: tuple[int, ...]
    ee_pos: tuple[int, ...]
    low_dim: dict[str, tuple[int, ...]] = field(default_factory=dict)
    cameras: dict[str, dict[str, tuple[int, ...]]] = field(default_factory=dict)
    # What the reader's index knows beyond the episode's contents (not compared):
    ee_pos_key: str = field(default="", compare=False)  # the key ee_pos is read from
    ee_from_state: bool = field(default=False, compare=False)  # ee_pos is state[:3]
    missing_cameras: tuple[str, ...] = field(default=(), compare=False)  # files absent
    extras: tuple[str, ...] = field(default=(), compare=False)  # rewards, dones, states

    @classmethod
    def of(cls, ep: Episode) -> EpisodeInfo:
        return cls(
            key=ep.key,
            length=len(ep),
            task=ep.task,
            actions=tuple(ep.actions.shape[1:]),
            ee_pos=tuple(ep.ee_pos.shape[1:]),
            low_dim={k: tuple(v.shape[1:]) for k, v in ep.low_dim.items()},
            cameras={
                name: {
                    stream: tuple(getattr(cam, stream).shape[1:])
                    for stream in ("rgb", "depth", "segmentation")
                    if getattr(cam, stream) is not None
                }
                for name, cam in ep.cameras.items()
            },
        )


class LazyEpisodes(Sequence[Episode], Generic[R]):
    """A sequence of episodes built from small index records only when accessed.

    `describe(record)` (optional) answers `info(i)` from the index alone; without it
    `info` builds the episode.
    """

    def __init__(
        self,
        records: Sequence[R],
        build: Callable[[R], Episode],
        describe: Callable[[R], EpisodeInfo] | None = None,
    ) -> None:
        self._records = records
        self._build = build
        self._describe = describe

    def __len__(self) -> int:
        return len(self._records)

    def __getitem__(self, i: int) -> Episode:  # type: ignore[override]
        if not isinstance(i, int | np.integer):
            raise TypeError("episode index must be an int")
        return self._build(self._records[int(i)])

    @property
    def records(self) -> Sequence[R]:
        return self._records

    def info(self, i: int) -> EpisodeInfo:
        rec = self._records[i]
        return self._describe(rec) if self._describe else EpisodeInfo.of(self._build(rec))


def episode_infos(ds: Dataset) -> Iterator[EpisodeInfo]:
    """`EpisodeInfo` of every episode, from the reader's index when it has one.

    Readers put their `LazyEpisodes` in `Dataset.meta["index"]` (Dataset has no field
    for it); any other dataset is described by building its episodes.
    """
    lazy = ds.meta.get("index")
    for i in range(len(ds)):
        yield lazy.info(i) if isinstance(lazy, LazyEpisodes) else EpisodeInfo.of(ds[i])


class HandleCache(Generic[H]):
    """At most `maxsize` open file handles, least recently used closed first.

    Reopens after a fork (a handle inherited by a worker process is not safe to use).
    """

    def __init__(
        self, opener: Callable[[str], H], closer: Callable[[H], Any], maxsize: int = 8
    ) -> None:
        self._opener = opener
        self._closer = closer
        self._maxsize = maxsize
        self._handles: OrderedDict[str, H] = OrderedDict()
        self._pid = os.getpid()

    def get(self, path: str) -> H:
        if self._pid != os.getpid():
            self._handles.clear()  # the parent's handles: drop without closing
            self._pid = os.getpid()
        handle = self._handles.get(path)
        if handle is not None:
            self._handles.move_to_end(path)
            return handle
        handle = self._opener(path)
        self._handles[path] = handle
        while len(self._handles) > self._maxsize:
            _, old = self._handles.popitem(last=False)
            self._closer(old)
        return handle

    def __getstate__(self) -> dict[str, Any]:
        # Open handles never cross a process boundary (DataLoader workers, spawn).
        state = self.__dict__.copy()
        state["_handles"] = OrderedDict()
        return state

    def close(self) -> None:
        while self._handles:
            _, old = self._handles.popitem(last=False)
            self._closer(old)


def normalize_index(index: Index, n: int) -> tuple[Any, np.ndarray | None, bool]:
    """Turn an index into (sorted unique selector, inverse to restore order, is_single).

    Backends such as h5py need increasing indices; the inverse undoes the sort.
    """
    if isinstance(index, int | np.integer):
        i = int(index)
        if i < -n or i >= n:
            raise IndexError(f"frame index {i} out of range for {n} frames")
        return i % n, None, True
    if isinstance(index, slice):
        return index, None, False
    arr = np.asarray(index, dtype=np.int64).reshape(-1)
    if arr.size and (arr.min() < -n or arr.max() >= n):
        raise IndexError(f"frame indices out of range for {n} frames")
    arr = arr % n if n else arr
    uniq, inverse = np.unique(arr, return_inverse=True)
    return uniq, inverse, False
