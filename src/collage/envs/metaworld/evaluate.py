"""Roll out a `RolloutPolicy` on a Meta-World task and score it by `info["success"]`.

Episode e of `evaluate(..., seed=S)` starts from the state of simulator seed
`eval_seed(S, e)`, a range no demonstration seed reaches (see `tasks`). An episode is
a success if the simulator reports success at any step within `max_steps`; it stops
there. Before each episode the policy is `reset()` and Python's, NumPy's and (when
loaded) torch's global generators are seeded from the episode seed, so a stochastic
policy is reproducible whichever worker runs the episode. Nothing is rendered unless the
policy names cameras or a video is asked for. `EvalResult` and `EpisodeRecord` live in
`collage.envs.results` (one format for every simulator) and are re-exported here.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from collage.envs.metaworld.tasks import INSTRUCTIONS, canonical_task, env_name, eval_seed
from collage.envs.metaworld.workers import WorkerCache, run_all
from collage.envs.results import (
    VIDEO_FPS,
    VIDEO_SUFFIXES,
    EpisodeRecord,
    EvalResult,
    check_video_path,
    seed_globals,
    write_video,
)
from collage.errors import UserError
from collage.policy_api import Observation, RolloutPolicy
from collage.progress import bar as progress_bar

log = logging.getLogger(__name__)

__all__ = [
    "VIDEO_FPS",
    "VIDEO_SUFFIXES",
    "EpisodeRecord",
    "EvalResult",
    "evaluate",
    "observation",
    "run_episodes",
    "write_video",
]


@dataclass(frozen=True)
class _EvalJob:
    task: str
    policy: Any
    episodes: tuple[int, ...]
    seeds: tuple[int, ...]
    max_steps: int
    image_size: int
    video_episode: int  # -1: none in this job
    video_camera: str
    video_size: int


@dataclass
class _EpisodeOut:
    record: EpisodeRecord
    video: list[np.ndarray] = field(default_factory=list)


def observation(state: np.ndarray, images: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The policy's view of one step (names as in the demonstration files)."""
    s = np.asarray(state, dtype=np.float32)
    obs: dict[str, np.ndarray] = {"state": s, "ee_pos": s[:3].copy(), "gripper": s[3:4].copy()}
    for cam, img in images.items():
        obs[f"image/{cam}"] = img
    return obs


def _actions(out: Any, task: str) -> np.ndarray:
    a = np.asarray(out, dtype=np.float64)
    if a.ndim == 1:
        a = a[None]
    if a.ndim != 2 or a.shape[1] != 4 or a.shape[0] < 1:
        raise ValueError(f"{task}: policy returned shape {a.shape}; expected [4] or [h, 4]")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{task}: policy returned non-finite actions")
    return a


def run_episodes(job: _EvalJob, cache: WorkerCache) -> list[_EpisodeOut]:
    sim = cache.sim(job.task)
    policy = job.policy
    cams = tuple(policy.cameras)
    rigs = {c: cache.rig(job.task, c, job.image_size, depth=False, mask=False) for c in cams}
    instruction = INSTRUCTIONS[job.task]
    outs = []
    for episode, seed in zip(job.episodes, job.seeds, strict=True):
        video_rig = None
        if episode == job.video_episode:
            video_rig = cache.rig(
                job.task, job.video_camera, job.video_size, depth=False, mask=False
            )
        state, _ = sim.reset(seed, job.max_steps)
        seed_globals(seed)
        policy.reset()
        frames = [video_rig.rgb()] if video_rig is not None else []
        history: list[Observation] = [observation(state, {c: r.rgb() for c, r in rigs.items()})]
        steps, success = 0, False
        while steps < job.max_steps and not success:
            for action in _actions(policy(history, instruction), job.task):
                state, success, truncated = sim.step(action)
                steps += 1
                if video_rig is not None:
                    frames.append(video_rig.rgb())
                if success or truncated or steps >= job.max_steps:
                    break
                history.append(observation(state, {c: r.rgb() for c, r in rigs.items()}))
            if truncated:
                break
        outs.append(_EpisodeOut(EpisodeRecord(episode, seed, success, steps), frames))
    return outs


def evaluate(
    policy: RolloutPolicy,
    task: str,
    *,
    episodes: int = 50,
    seed: int = 0,
    workers: int = 1,
    max_steps: int = 500,
    video_path: str | os.PathLike[str] | None = None,
    image_size: int | None = None,
    video_camera: str | None = None,
    video_size: int = 256,
) -> EvalResult:
    """Success rate of `policy` on `task` over `episodes` seeded rollouts.

    `image_size` must be the demos' size (the policy sees "image/<cam>" frames exactly
    as stored there); None takes the policy's `render_size` where it names one (a policy
    on frozen visual features records the size its vectors came from), else 128.
    `video_path` (.mp4 or .gif) records episode 0 from `video_camera`
    (default: the policy's first camera, else "corner") at `video_size`². `workers=0`
    runs in this process. The policy is pickled to each worker.
    """
    from collage.envs.metaworld.cameras import DEFAULT_CAMERA, check_camera

    task = canonical_task(task)
    if episodes < 1:
        raise UserError(f"episodes: must be >= 1, got {episodes}")
    if not 1 <= max_steps <= 10_000:
        raise UserError(f"max_steps: must be in [1, 10000], got {max_steps}")
    if workers < 0:
        raise UserError(f"workers: must be >= 0, got {workers}")
    cams = tuple(getattr(policy, "cameras", ()))
    for cam in cams:
        check_camera(cam)
    wanted = int(getattr(policy, "render_size", 0) or 0)
    if image_size is None:
        image_size = wanted or 128
    elif wanted and cams and image_size != wanted:
        raise UserError(
            f"image_size: {image_size}, but the policy's visual features were computed from "
            f"{wanted}×{wanted} frames; render at {wanted}"
        )
    video = check_video_path(video_path)
    cam_for_video = check_camera(video_camera or (cams[0] if cams else DEFAULT_CAMERA))
    seeds = [eval_seed(seed, e) for e in range(episodes)]
    n_jobs = min(episodes, max(1, 2 * workers))
    per_job = math.ceil(episodes / n_jobs)
    jobs = [
        _EvalJob(
            task=task,
            policy=policy,
            episodes=tuple(range(lo, min(lo + per_job, episodes))),
            seeds=tuple(seeds[lo : lo + per_job]),
            max_steps=max_steps,
            image_size=image_size,
            video_episode=0 if (video is not None and lo == 0) else -1,
            video_camera=cam_for_video,
            video_size=video_size,
        )
        for lo in range(0, episodes, per_job)
    ]
    render = bool(cams) or video is not None
    records: list[EpisodeRecord] = []
    frames: list[np.ndarray] = []
    with progress_bar(
        total=episodes, desc=f"eval {env_name(task)}", unit="ep", disable=None
    ) as bar:
        for _job, outs in run_all(run_episodes, jobs, workers=workers, render=render):
            for out in outs:
                records.append(out.record)
                if out.video:
                    frames = out.video
            bar.update(len(outs))
            done = sum(r.success for r in records)
            bar.set_postfix_str(f"success {done}/{len(records)}")
    records.sort(key=lambda r: r.episode)
    if video is not None:
        write_video(video, frames)
    rate = sum(r.success for r in records) / len(records)
    log.info("%s: success %.3f over %d episodes", task, rate, len(records))
    return EvalResult(task, INSTRUCTIONS[task], rate, records, video)
