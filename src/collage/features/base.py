"""The encoder interface every modality implements, and its stable id.

An encoder splits its work in two so the store can overlap them: `prepare` (decode,
resize, optical flow, point clouds; numpy/OpenCV, run in a background thread) turns a
slice of an episode into model inputs `[rows, cameras, ...]`, and `forward` (the model,
in the main thread) turns a batch of inputs `[B, ...]` into float32 vectors `[B, D]`.
Per-camera vectors of one row are averaged (the paper does this for DROID).
"""

from __future__ import annotations

import dataclasses
import hashlib
from abc import ABC, abstractmethod
from collections.abc import Iterator, Sequence
from typing import Any, ClassVar, Self

import numpy as np

from collage.data.episode import Episode
from collage.errors import UserError
from collage.hashing import stable_hash


def select_cameras(
    episode: Episode, cameras: Sequence[str] | None, streams: Sequence[str]
) -> list[str]:
    """Camera names to use for `episode`: the requested ones, else all that have `streams`."""
    names = _names(episode, cameras, streams)
    for n in names:
        for s in streams:
            length = getattr(episode.cameras[n], s).shape[0]
            if length != len(episode):
                raise UserError(
                    f"episode {episode.key}: camera {n} has {length} {s} frames for "
                    f"{len(episode)} steps"
                )
    return names


def _names(episode: Episode, cameras: Sequence[str] | None, streams: Sequence[str]) -> list[str]:
    if cameras is None:
        names = [
            n
            for n in sorted(episode.cameras)
            if all(getattr(episode.cameras[n], s) is not None for s in streams)
        ]
        if not names:
            raise UserError(
                f"episode {episode.key}: no camera has {'+'.join(streams)} "
                f"(cameras: {sorted(episode.cameras) or 'none'})"
            )
        return names
    for n in cameras:
        cam = episode.cameras.get(n)
        if cam is None:
            raise UserError(
                f"--embed-camera {n}: episode {episode.key} has no such camera "
                f"(has: {', '.join(sorted(episode.cameras)) or 'none'})"
            )
        missing = [s for s in streams if getattr(cam, s) is None]
        if missing:
            raise UserError(
                f"--embed-camera {n}: episode {episode.key} has no {', '.join(missing)}"
            )
    return list(cameras)


class Encoder(ABC):
    """Maps every frame (or, with `per_episode`, every episode) to a float32 vector.

    Subclasses set `name`, `family` (an encoder family of collage.modalities), a frozen
    dataclass `Config`, and implement `dim`, `weights_hash`, `prepare` and `forward`.
    """

    name: ClassVar[str]
    family: ClassVar[str]
    per_episode: ClassVar[bool] = False
    trainable: ClassVar[bool] = False
    Config: ClassVar[type]
    # Bump when the code changes what vectors the same config and weights give: it is part
    # of the id, so stores and caches holding the old vectors stop matching.
    revision: ClassVar[int] = 0

    def __init__(self, config: Any) -> None:
        self.config = config
        # Where the model runs ("cpu" or "cuda[:N]"; `to`). Not part of the id, which says
        # which model this is: the store's folder name and meta.json and the fit and embed
        # stage keys add it.
        self.device = "cpu"

    def to(self, device: str) -> Self:
        """Run the model on `device` from now on (checked: a missing CUDA device is one
        line). Returns self."""
        from collage.devices import require_device

        require_device(device, f"encoder {self.name}: device")
        self.device = device
        return self

    @classmethod
    def from_options(cls, **options: Any) -> Encoder:
        """Build from keyword options, turning unknown or ill-typed ones into a UserError."""
        return cls(cls.config_from_options(**options))

    @classmethod
    def config_from_options(cls, *, where: str = "", **options: Any) -> Any:
        """The checked `Config` for keyword options (no weights loaded)."""
        from collage.settings import validate

        return validate(cls.Config, options, where or f"encoder {cls.name}")

    # -- identity -----------------------------------------------------------------

    @property
    @abstractmethod
    def dim(self) -> int: ...

    @abstractmethod
    def weights_hash(self) -> str:
        """Content hash of everything learned (weights, normalisation statistics)."""

    def identity(self) -> dict[str, Any]:
        """What the id covers: name, configuration, weights (and, if trained, training)."""
        ident = {
            "name": self.name,
            "config": dataclasses.asdict(self.config),
            "weights": self.weights_hash(),
        }
        if self.revision:  # absent at 0, so the ids of encoders never revised stay as they were
            ident["revision"] = self.revision
        return ident

    @property
    def id(self) -> str:
        """Stable id: `name:hash(name, config, weights)`; changes whenever a vector could."""
        return f"{self.name}:{stable_hash(self.identity())}"

    def metadata(self) -> dict[str, Any]:
        """Facts stored beside the embeddings (JSON-serialisable)."""
        return {**self.identity(), "id": self.id, "modality": self.family, "dim": self.dim}

    # -- computation --------------------------------------------------------------

    def reads(self) -> tuple[str, ...]:
        """The episode streams the vectors depend on (names of
        `collage.data.fingerprint.ALL_STREAMS`); the store keys its folders by the
        fingerprint of exactly these, so nothing else can make them stale or break them."""
        from collage.modalities import FAMILIES  # what the family declares

        return FAMILIES[self.family].reads

    def rows(self, episode: Episode) -> int:
        """Vectors this encoder gives an episode: one per frame, or one if `per_episode`."""
        return 1 if self.per_episode else len(episode)

    @abstractmethod
    def prepare(
        self, episode: Episode, cameras: Sequence[str] | None, start: int, stop: int
    ) -> np.ndarray:
        """Model inputs for rows [start, stop) of `episode`: `[stop - start, n_cameras, ...]`.

        Runs in a background thread: numpy/OpenCV only, no shared mutable state.
        """

    @abstractmethod
    def forward(self, batch: np.ndarray) -> np.ndarray:
        """Vectors `[B, dim]` float32 for a batch of inputs `[B, ...]`."""

    def encode_rows(self, units: np.ndarray) -> np.ndarray:
        """`[rows, cameras, ...]` inputs → `[rows, dim]` vectors, cameras averaged."""
        rows, n_cams = units.shape[:2]
        out = self.forward(units.reshape(rows * n_cams, *units.shape[2:]))
        out = np.asarray(out, dtype=np.float32).reshape(rows, n_cams, -1)
        return out[:, 0] if n_cams == 1 else out.mean(axis=1, dtype=np.float32)

    def iter_chunks(
        self, episode: Episode, cameras: Sequence[str] | None, chunk_rows: int
    ) -> Iterator[np.ndarray]:
        """Prepared inputs of a whole episode, `chunk_rows` rows at a time."""
        n = self.rows(episode)
        for start in range(0, n, chunk_rows):
            yield self.prepare(episode, cameras, start, min(n, start + chunk_rows))

    def encode_episode(
        self, episode: Episode, cameras: Sequence[str] | None = None, *, batch_size: int = 32
    ) -> np.ndarray:
        """All vectors of one episode, `[rows, dim]` float32 (no cache)."""
        parts = [
            self.encode_rows(u) for u in self.iter_chunks(episode, cameras, max(1, batch_size))
        ]
        if not parts:
            return np.zeros((0, self.dim), dtype=np.float32)
        return np.concatenate(parts, axis=0)

    def encode_frames(
        self,
        rgb: np.ndarray | None = None,
        *,
        depth: np.ndarray | None = None,
        segmentation: np.ndarray | None = None,
        intrinsics: np.ndarray | None = None,
        batch_size: int = 32,
    ) -> np.ndarray:
        """Vectors of a bare frame sequence from one camera (e.g. live frames in a rollout).

        rgb `[T, H, W, 3]` uint8; depth/segmentation `[T, H, W]` and intrinsics for shape.
        Frame-to-frame encoders (motion) treat the frames as one episode.
        """
        from collage.data.episode import Camera

        src = rgb if rgb is not None else depth
        if src is None:
            raise UserError(f"encoder {self.name}: encode_frames needs rgb or depth frames")
        t = len(src)
        ep = Episode(
            key="frames",
            instruction="",
            actions=np.zeros((t, 0), np.float32),
            ee_pos=np.zeros((t, 3), np.float32),
            cameras={
                "frames": Camera(
                    rgb=rgb, depth=depth, segmentation=segmentation, intrinsics=intrinsics
                )
            },
        )
        return self.encode_episode(ep, batch_size=batch_size)


def hash_state_dict(state: dict[str, Any]) -> str:
    """Content hash of a torch state dict (names, shapes, dtypes and bytes)."""
    h = hashlib.blake2b(digest_size=16)
    for key in sorted(state):
        value = state[key]
        h.update(key.encode())
        if hasattr(value, "detach"):
            arr = value.detach().cpu().contiguous()
            h.update(str(tuple(arr.shape)).encode() + str(arr.dtype).encode())
            # Through uint8 so every dtype (bf16 included) hashes by its raw bytes.
            h.update(arr.reshape(-1).view(dtype=_torch_uint8()).numpy().tobytes())
        else:
            h.update(repr(value).encode())
    return h.hexdigest()


def _torch_uint8() -> Any:
    import torch

    return torch.uint8


def hash_file(path: str, *, chunk: int = 1 << 22) -> str:
    """Content hash of a file, read in chunks."""
    h = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()
