"""`frame-index`: each frame's index in its episode, and nothing learned.

The embedding of the `random` modality (collage.modalities), whose retrieval kind reads
only the prior's episode lengths and the target's segments. It gives that modality a
store like any other (so the stage graph, the store's checks and `collage retrieve` treat
it the same) at no cost: one float per frame, computed from the episode's length.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from collage.data.episode import Episode
from collage.features.base import Encoder
from collage.settings import settings


@settings
@dataclass(frozen=True)
class FrameIndexConfig:
    """No options: the vector is the frame's index."""


class FrameIndexEncoder(Encoder):
    """Each frame's index in its episode (1-d); for the random-windows chance baseline."""

    name: ClassVar[str] = "frame-index"
    family: ClassVar[str] = "state"
    Config: ClassVar[type] = FrameIndexConfig

    @property
    def dim(self) -> int:
        return 1

    def weights_hash(self) -> str:
        return "none"

    def reads(self) -> tuple[str, ...]:
        return ("actions",)  # only its length matters; every episode has actions

    def prepare(
        self, episode: Episode, cameras: Sequence[str] | None, start: int, stop: int
    ) -> np.ndarray:
        return np.arange(start, stop, dtype=np.float32)[:, None, None]  # [rows, 1, 1]

    def forward(self, batch: np.ndarray) -> np.ndarray:
        return np.asarray(batch, dtype=np.float32).reshape(len(batch), 1)
