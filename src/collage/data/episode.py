"""The data model every stage shares: `Episode`, `Camera`, `Provenance`, `Dataset`.

Readers build these; nothing downstream knows which file format an episode came from.
Pixels are lazy: a `Camera` holds `LazyArray`s that read frames only when indexed, so
opening a folder of thousands of episodes reads no pixels.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from collage.data.fingerprint import StoredBytes, episode_digest, fingerprint, parse_streams

Index = int | slice | np.ndarray | Sequence[int]


class LazyArray:
    """An array-like that loads on indexing: `shape`, `dtype`, `len()`, `[...]`, `np.asarray`.

    `loader(index)` must return `np.ndarray` for an int, slice or sorted int array along
    the first axis. Readers give one per camera stream (HDF5 dataset, video, JPEG list),
    with `stored` saying where its bytes are (see `collage.data.fingerprint`).
    """

    def __init__(
        self,
        shape: tuple[int, ...],
        dtype: np.dtype | type,
        loader: Callable[[Index], np.ndarray],
        *,
        stored: StoredBytes | None = None,
    ) -> None:
        self.shape = tuple(int(s) for s in shape)
        self.dtype = np.dtype(dtype)
        self._loader = loader
        # Where the file keeps this stream's bytes: fingerprints hash them, undecoded.
        self.stored = stored

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, index: Index) -> np.ndarray:
        return np.asarray(self._loader(index))

    def __array__(self, dtype: Any = None, copy: Any = None) -> np.ndarray:
        out = self[slice(None)]
        return out.astype(dtype) if dtype is not None else out

    def __repr__(self) -> str:
        return f"LazyArray(shape={self.shape}, dtype={self.dtype})"


ArrayLike = np.ndarray | LazyArray


@dataclass
class Camera:
    """One camera stream of an episode.

    rgb: [T, H, W, 3] uint8. depth: [T, H, W] float32 meters. segmentation: [T, H, W]
    integer ids or a 0/1 foreground mask. intrinsics: [3, 3]; extrinsics: [4, 4]
    camera-to-world.
    """

    rgb: ArrayLike | None = None
    depth: ArrayLike | None = None
    segmentation: ArrayLike | None = None
    intrinsics: np.ndarray | None = None
    extrinsics: np.ndarray | None = None

    @property
    def resolution(self) -> tuple[int, int] | None:
        """(height, width) of the RGB (or depth) stream."""
        src = self.rgb if self.rgb is not None else self.depth
        return None if src is None else (int(src.shape[1]), int(src.shape[2]))


@dataclass(frozen=True)
class Provenance:
    """Where an episode (or a slice of one) came from."""

    source: str
    episode_key: str
    task: str
    start: int = 0
    end: int | None = None  # exclusive; None means the episode's end
    fingerprint: str = ""  # content hash of the source episode (`episode_fingerprint`)


@dataclass
class Episode:
    """One demonstration.

    actions [T, A] float32; ee_pos [T, 3] float32 (end-effector position); low_dim:
    per-step low-dimensional observations by name, each [T, ...]; cameras by name.
    attrs: small per-episode facts (success flag, seed, task variation, ...).
    rewards [T] float32 and dones [T] uint8: the source's, where it has them (robomimic
    trains on both; the writer fills in zeros and a final done when they are absent).
    states: the simulator states [T, S] float64 where the file stores them (robomimic /
    LIBERO `states`: MuJoCo's flattened time, qpos, qvel), which a simulator can replay.
    """

    key: str
    instruction: str
    actions: np.ndarray
    ee_pos: np.ndarray
    low_dim: dict[str, np.ndarray] = field(default_factory=dict)
    cameras: dict[str, Camera] = field(default_factory=dict)
    provenance: Provenance | None = None
    attrs: dict[str, Any] = field(default_factory=dict)
    rewards: np.ndarray | None = None
    dones: np.ndarray | None = None
    states: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.actions.shape[0])

    @property
    def task(self) -> str:
        return self.provenance.task if self.provenance else self.instruction


def episode_fingerprint(ep: Episode) -> str:
    """Content hash of every stream of an episode (see `collage.data.fingerprint`)."""

    return episode_digest(ep)


class Dataset(Sequence[Episode]):
    """An indexable sequence of episodes with stable content fingerprints.

    `episodes` may be a list or any sequence that builds episodes on access (readers use
    this to stay lazy). `fingerprint` covers every stream; `fingerprint_of(streams,
    cameras)` only what a result reads (see `collage.data.fingerprint`). Each is computed
    once, on first use.
    """

    def __init__(
        self,
        episodes: Sequence[Episode],
        *,
        path: str = "",
        format: str = "",
        meta: Mapping[str, Any] | None = None,
    ) -> None:
        self._episodes = episodes
        self.path = path
        self.format = format
        self.meta: dict[str, Any] = dict(meta or {})
        self._fingerprints: dict[tuple[Any, ...], str] = {}

    def __len__(self) -> int:
        return len(self._episodes)

    def __getitem__(self, i: int) -> Episode:  # type: ignore[override]
        return self._episodes[i]

    def __iter__(self) -> Iterator[Episode]:
        for i in range(len(self)):
            yield self._episodes[i]

    @property
    def fingerprint(self) -> str:
        """Fingerprint of every stream of every camera."""
        return self.fingerprint_of()

    def fingerprint_of(
        self, streams: Iterable[str] | None = None, cameras: Sequence[str] | None = None
    ) -> str:
        """Fingerprint of `streams` only (None: all; names in
        `collage.data.fingerprint.ALL_STREAMS`, or `low_dim/<key>`) of `cameras` (None:
        every camera). An encoder's `reads()` names its streams."""

        key = (parse_streams(streams), None if cameras is None else tuple(cameras))
        if key not in self._fingerprints:
            self._fingerprints[key] = fingerprint(self, streams=key[0], cameras=key[1])
        return self._fingerprints[key]

    def lengths(self) -> np.ndarray:
        return np.array([len(ep) for ep in self], dtype=np.int64)

    def task_counts(self) -> dict[str, int]:
        """Episodes per task (the provenance task, else the instruction)."""
        return dict(Counter(ep.task for ep in self))
