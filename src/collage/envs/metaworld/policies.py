"""Reference policies for the evaluation harness: Meta-World's scripted expert, random.

Both follow `collage.policy_api.RolloutPolicy` and read no camera, so evaluating them
renders nothing.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np

from collage.envs.metaworld.tasks import canonical_task, env_name
from collage.policy_api import Observation


class ScriptedExpertPolicy:
    """Meta-World's own scripted policy for `task`, acting on the 39-d "state"."""

    cameras: tuple[str, ...] = ()

    def __init__(self, task: str) -> None:
        self.task = canonical_task(task)
        self._expert: Any = None

    def reset(self) -> None:
        if self._expert is None:
            from metaworld.policies import ENV_POLICY_MAP

            self._expert = ENV_POLICY_MAP[env_name(self.task)]()

    def __call__(self, history: Sequence[Observation], instruction: str) -> np.ndarray:
        self.reset()
        state = np.asarray(history[-1]["state"], dtype=np.float64)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the experts' gains trip a clipping warning
            action = self._expert.get_action(state)
        return np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)

    def __getstate__(self) -> dict[str, Any]:
        return {"task": self.task, "_expert": None}


class RandomPolicy:
    """Uniform actions in [-1, 1]^action_dim (4 for Meta-World, 7 for LIBERO).

    Draws come from a generator seeded by (`seed`, a number taken from NumPy's global
    generator at `reset()`); the harness seeds that per episode, so each episode's
    actions are reproducible and differ between episodes.
    """

    cameras: tuple[str, ...] = ()

    def __init__(self, seed: int = 0, action_dim: int = 4) -> None:
        self.seed = int(seed)
        self.action_dim = int(action_dim)
        self._rng = np.random.default_rng(self.seed)

    def reset(self) -> None:
        self._rng = np.random.default_rng([self.seed, int(np.random.randint(2**31))])

    def __call__(self, history: Sequence[Observation], instruction: str) -> np.ndarray:
        return self._rng.uniform(-1.0, 1.0, size=self.action_dim).astype(np.float32)
