"""LIBERO: evaluate policies on the official init states, replay datasets for depth and masks.

`evaluate(policy, task, suite=..., ...)` scores a `RolloutPolicy` with LIBERO's success
predicates (returns the same `EvalResult` as Meta-World's); `replay.replay_dataset`
(`collage generate libero --replay`) re-renders a dataset's stored states with depth,
masks and calibration. LIBERO is an install step of its own (`make libero`): `available()`
says whether it is there, `require()` stops with one line saying how to install it.
Importing this package imports neither LIBERO nor mujoco. See docs/libero.md.
"""

from collage.envs.libero.evaluate import evaluate
from collage.envs.libero.install import available, require
from collage.envs.libero.tasks import (
    MAX_STEPS,
    SETTLE_STEPS,
    SUITES,
    LiberoTask,
    episode_seed,
    find_task,
    get_task,
    init_state_index,
    init_states,
    match_task,
    suite_tasks,
)
from collage.envs.results import EpisodeRecord, EvalResult

__all__ = [
    "MAX_STEPS",
    "SETTLE_STEPS",
    "SUITES",
    "EpisodeRecord",
    "EvalResult",
    "LiberoTask",
    "available",
    "episode_seed",
    "evaluate",
    "find_task",
    "get_task",
    "init_state_index",
    "init_states",
    "match_task",
    "require",
    "suite_tasks",
]
