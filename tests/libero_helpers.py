"""Test policies for the LIBERO harness (recording lives in `collage.envs.libero.record`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np


class ReplayPolicy:
    """Plays fixed actions one per call and keeps the observation history it was shown."""

    def __init__(self, actions: np.ndarray, cameras: tuple[str, ...]) -> None:
        self.actions = np.asarray(actions)
        self.cameras = cameras
        self.history: list[Any] = []
        self.instructions: list[str] = []

    def reset(self) -> None:
        self.history = []

    def __call__(self, history: Any, instruction: str) -> np.ndarray:
        self.history = history  # the harness appends to this list as the episode goes
        self.instructions.append(instruction)
        return self.actions[len(history) - 1]


class TrajectoryLogger:
    """Random 7-d actions (from the harness-seeded NumPy generator); writes what it saw.

    Each episode's low-dim observations go to `folder/<key>.npy`, the key drawn at
    `reset()`, so two evaluations can be compared trajectory by trajectory, whichever
    worker ran an episode.
    """

    cameras: tuple[str, ...] = ()

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder)
        self._key = 0
        self._seen: list[np.ndarray] = []
        self._rng = np.random.default_rng(0)

    def reset(self) -> None:
        self._key = int(np.random.randint(2**31))
        self._rng = np.random.default_rng(self._key)
        self._seen = []

    def __call__(self, history: Any, instruction: str) -> np.ndarray:
        obs = history[-1]
        self._seen.append(
            np.concatenate([obs["ee_pos"], obs["joint_states"], obs["gripper_states"]])
        )
        np.save(self.folder / f"{self._key}.npy", np.stack(self._seen))
        return self._rng.uniform(-1.0, 1.0, size=7)
