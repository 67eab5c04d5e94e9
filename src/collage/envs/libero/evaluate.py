"""Roll out a `RolloutPolicy` on a LIBERO task from its official init states.

The protocol (the field's, as in OpenVLA's LIBERO evaluation):

- Episode e starts from the task's official init state `e mod N` (N = 50 for every task of
  the five suites), so `episodes = 50` runs each fixed init state once; more episodes wrap
  around to state 0 again (a stochastic policy then sees a state twice with other seeds).
- `settle_steps` (10) no-op steps with the gripper open let dropped objects come to rest;
  then the policy acts for at most `max_steps` steps (default per suite: libero_spatial
  220, libero_object 280, libero_goal 300, libero_10 520, libero_90 400).
- Success is LIBERO's own predicate (`done` from the env: the BDDL goal holds); the
  episode stops at the first success.

Before each episode the policy is `reset()` and Python's, NumPy's and torch's global
generators are seeded from the episode seed (`episode_seed(seed, e)`), which also draws
LIBERO's fixture placement (the ~2 cm jitter of cabinets, stoves, ... that LIBERO samples
at every reset, outside the init state); each episode's simulation starts clean (see
`sim`), so the success record is the same with 0 or N workers. The policy's observation
names and image orientation are the readers' for LIBERO's HDF5 files
(`sim.policy_observation`): pass the `image_orientation` its training data was read with.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from collage.data.options import ORIENTATIONS
from collage.envs.libero.install import require
from collage.envs.libero.sim import (
    LiberoCache,
    SimSpec,
    check_action,
    policy_observation,
    sim_camera,
)
from collage.envs.libero.tasks import (
    SETTLE_STEPS,
    check_suite,
    episode_seed,
    get_task,
    init_state_index,
    init_states,
)
from collage.envs.results import (
    EpisodeRecord,
    EvalResult,
    check_video_path,
    seed_globals,
    write_video,
)
from collage.envs.workers import run_all
from collage.errors import UserError
from collage.policy_api import Observation, RolloutPolicy
from collage.progress import bar as progress_bar

log = logging.getLogger(__name__)

DEFAULT_IMAGE_SIZE = 128  # LIBERO's datasets: 128 x 128
DEFAULT_VIDEO_CAMERA = "agentview"


@dataclass(frozen=True)
class _EvalJob:
    spec: SimSpec
    policy: Any
    cameras: tuple[str, ...]  # dataset camera names the policy reads
    instruction: str
    episodes: tuple[int, ...]
    seeds: tuple[int, ...]
    states: tuple[int, ...]  # init state index per episode
    max_steps: int
    settle_steps: int
    orientation: str
    video_episode: int  # -1: none in this job
    video_camera: str  # model camera
    video_size: int


@dataclass
class _EpisodeOut:
    record: EpisodeRecord
    video: list[np.ndarray] = field(default_factory=list)


def run_episodes(job: _EvalJob, cache: LiberoCache) -> list[_EpisodeOut]:
    sim = cache.sim(job.spec)
    policy = job.policy
    starts = init_states(job.spec.suite, job.spec.task)
    outs = []
    for episode, seed, state in zip(job.episodes, job.seeds, job.states, strict=True):
        video = episode == job.video_episode
        raw = sim.start(starts[state], job.settle_steps, seed=seed)
        seed_globals(seed)
        policy.reset()
        frames = [sim.frame(job.video_camera, job.video_size)] if video else []
        history: list[Observation] = [policy_observation(raw, job.cameras, job.orientation)]
        steps, success = 0, False
        while steps < job.max_steps and not success:
            for action in check_action(policy(history, job.instruction), job.spec.task):
                raw, success = sim.step(action)
                steps += 1
                if video:
                    frames.append(sim.frame(job.video_camera, job.video_size))
                if success or steps >= job.max_steps:
                    break
                history.append(policy_observation(raw, job.cameras, job.orientation))
        outs.append(_EpisodeOut(EpisodeRecord(episode, seed, success, steps), frames))
        log.debug(
            "%s episode %d (init state %d): success=%s steps=%d",
            job.spec.task,
            episode,
            state,
            success,
            steps,
        )
    return outs


def evaluate(
    policy: RolloutPolicy,
    task: str,
    *,
    suite: str,
    episodes: int = 50,
    seed: int = 0,
    workers: int = 1,
    max_steps: int | None = None,
    video_path: str | os.PathLike[str] | None = None,
    image_size: int = DEFAULT_IMAGE_SIZE,
    image_orientation: str = "as-stored",
    instruction: str | None = None,
    settle_steps: int = SETTLE_STEPS,
    video_camera: str | None = None,
    video_size: int = 256,
) -> EvalResult:
    """Success rate of `policy` on LIBERO `task` of `suite` over `episodes` rollouts.

    `task` is LIBERO's task name (`<task>_demo` and the task's index in the suite work too;
    `tasks.match_task` maps a dataset to it). `max_steps` defaults to the suite's limit.
    `image_size` must be the training frames' size (LIBERO's files: 128) and
    `image_orientation` the reader option they were read with (the policy then sees
    "image/<camera>" exactly as the reader gave it). `instruction` defaults to the task's
    BDDL language, which LIBERO's files carry as their instruction. `video_path` (.mp4 or
    .gif) records episode 0, upright, from `video_camera` (default agentview) at
    `video_size`². `workers=0` runs in this process; the policy is pickled to each worker.
    (Its length is its signature and this docstring; the body is the episode loop.)
    """
    require()
    suite = check_suite(suite)
    spec_task = get_task(suite, task)
    if episodes < 1:
        raise UserError(f"episodes: must be >= 1, got {episodes}")
    steps = spec_task.max_steps if max_steps is None else int(max_steps)
    if not 1 <= steps <= 10_000:
        raise UserError(f"max_steps: must be in [1, 10000], got {steps}")
    if workers < 0:
        raise UserError(f"workers: must be >= 0, got {workers}")
    if not 0 <= settle_steps <= 1_000:
        raise UserError(f"settle_steps: must be in [0, 1000], got {settle_steps}")
    if not 16 <= image_size <= 1024:
        raise UserError(f"image_size: must be in [16, 1024], got {image_size}")
    if image_orientation not in ORIENTATIONS:
        raise UserError(
            f"image_orientation: {image_orientation!r} is not one of {', '.join(ORIENTATIONS)}"
        )
    cams = tuple(getattr(policy, "cameras", ()))
    video = check_video_path(video_path)
    n_states = len(init_states(suite, spec_task.name))
    seeds = [episode_seed(seed, e) for e in range(episodes)]
    spec = SimSpec(
        suite=suite,
        task=spec_task.name,
        cameras=tuple(dict.fromkeys(sim_camera(c) for c in cams)),
        height=image_size,
        width=image_size,
        render=bool(cams) or video is not None,
    )
    n_jobs = min(episodes, max(1, 2 * workers))
    per_job = math.ceil(episodes / n_jobs)
    jobs = [
        _EvalJob(
            spec=spec,
            policy=policy,
            cameras=cams,
            instruction=instruction or spec_task.instruction,
            episodes=tuple(range(lo, min(lo + per_job, episodes))),
            seeds=tuple(seeds[lo : lo + per_job]),
            states=tuple(
                init_state_index(e, n_states) for e in range(lo, min(lo + per_job, episodes))
            ),
            max_steps=steps,
            settle_steps=settle_steps,
            orientation=image_orientation,
            video_episode=0 if (video is not None and lo == 0) else -1,
            video_camera=sim_camera(video_camera or DEFAULT_VIDEO_CAMERA),
            video_size=video_size,
        )
        for lo in range(0, episodes, per_job)
    ]
    records: list[EpisodeRecord] = []
    frames: list[np.ndarray] = []
    # LIBERO's robosuite imports its EGL context even without cameras: workers render-capable.
    with progress_bar(
        total=episodes, desc=f"eval {spec_task.name[:40]}", unit="ep", disable=None
    ) as bar:
        for _job, outs in run_all(
            run_episodes, jobs, workers=workers, render=True, cache=LiberoCache
        ):
            for out in outs:
                records.append(out.record)
                if out.video:
                    frames = out.video
            bar.update(len(outs))
            bar.set_postfix_str(f"success {sum(r.success for r in records)}/{len(records)}")
    records.sort(key=lambda r: r.episode)
    if video is not None:
        write_video(video, frames)
    rate = sum(r.success for r in records) / len(records)
    log.info("%s/%s: success %.3f over %d episodes", suite, spec_task.name, rate, len(records))
    return EvalResult(spec_task.name, instruction or spec_task.instruction, rate, records, video)
