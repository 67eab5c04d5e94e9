"""The data model every stage shares: `Episode`, `Camera`, `Provenance`, `Dataset`.

Readers build these; nothing downstream knows which file format an episode came from.
Pixels are lazy: a `Camera` holds `LazyArray`s that read frames only when indexed, so
opening a folder of thousands of episodes reads no pixels.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
from collections import Counter
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

Index = int | slice | np.ndarray | Sequence[int]


class LazyArray:
    """An array-like that loads on indexing: `shape`, `dtype`, `len()`, `[...]`, `np.asarray`.

    `loader(index)` must return `np.ndarray` for an int, slice or sorted int array along
    the first axis. Readers give one per camera stream (HDF5 dataset, video, JPEG list).
    """

    def __init__(
        self,
        shape: tuple[int, ...],
        dtype: np.dtype | type,
        loader: Callable[[Index], np.ndarray],
    ) -> None:
        self.shape = tuple(int(s) for s in shape)
        self.dtype = np.dtype(dtype)
        self._loader = loader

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


@dataclass
class Episode:
    """One demonstration.

    actions [T, A] float32; ee_pos [T, 3] float32 (end-effector position); low_dim:
    per-step low-dimensional observations by name, each [T, ...]; cameras by name.
    attrs: small per-episode facts (success flag, seed, task variation, ...).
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
    states: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.actions.shape[0])

    @property
    def task(self) -> str:
        return self.provenance.task if self.provenance else self.instruction


def _hash_array(h: Any, arr: ArrayLike) -> None:
    h.update(str(tuple(arr.shape)).encode())
    h.update(str(np.dtype(arr.dtype)).encode())
    h.update(np.ascontiguousarray(np.asarray(arr)).tobytes())


def episode_fingerprint(ep: Episode, *, pixels: bool = False) -> str:
    """Content hash of an episode.

    Always covers key, instruction, actions, ee_pos, low_dim and camera shapes. With
    `pixels=False` (the default, so fingerprinting reads no full videos) each camera
    stream contributes its first, middle and last frame, and an episode read from a file
    also hashes that file's size and modification time, so a file rewritten with other
    pixels changes the fingerprint even where the sampled frames agree (a rewrite with
    identical content only costs a cache miss, never a stale hit). `pixels=True` hashes
    every frame instead of the file's stat.
    """
    h = hashlib.blake2b(digest_size=16)
    if not pixels and ep.provenance is not None:
        with contextlib.suppress(OSError):
            st = os.stat(ep.provenance.source)
            h.update(f"stat:{st.st_size}:{st.st_mtime_ns}".encode())
    h.update(ep.key.encode())
    h.update(b"\0" + ep.instruction.encode())
    _hash_array(h, ep.actions)
    _hash_array(h, ep.ee_pos)
    for name in sorted(ep.low_dim):
        h.update(name.encode())
        _hash_array(h, ep.low_dim[name])
    for cam_name in sorted(ep.cameras):
        cam = ep.cameras[cam_name]
        h.update(cam_name.encode())
        for stream_name in ("rgb", "depth", "segmentation"):
            stream = getattr(cam, stream_name)
            if stream is None:
                continue
            h.update(stream_name.encode() + str(tuple(stream.shape)).encode())
            n = stream.shape[0]
            if pixels:
                _hash_array(h, stream)
            elif n:
                idx = sorted({0, n // 2, n - 1})
                _hash_array(h, stream[np.asarray(idx)])
        for mat_name in ("intrinsics", "extrinsics"):
            mat = getattr(cam, mat_name)
            if mat is not None:
                _hash_array(h, np.asarray(mat))
    return h.hexdigest()


class Dataset(Sequence[Episode]):
    """An indexable sequence of episodes with a stable content fingerprint.

    `episodes` may be a list or any sequence that builds episodes on access (readers use
    this to stay lazy). `fingerprint` is computed once, on first use.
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
        self._fingerprint: str | None = None

    def __len__(self) -> int:
        return len(self._episodes)

    def __getitem__(self, i: int) -> Episode:  # type: ignore[override]
        return self._episodes[i]

    def __iter__(self) -> Iterator[Episode]:
        for i in range(len(self)):
            yield self._episodes[i]

    @property
    def fingerprint(self) -> str:
        if self._fingerprint is None:
            h = hashlib.blake2b(digest_size=16)
            for ep in self:
                h.update(episode_fingerprint(ep).encode())
            self._fingerprint = h.hexdigest()
        return self._fingerprint

    def lengths(self) -> np.ndarray:
        return np.array([len(ep) for ep in self], dtype=np.int64)

    def task_counts(self) -> dict[str, int]:
        """Episodes per task (the provenance task, else the instruction)."""
        return dict(Counter(ep.task for ep in self))
