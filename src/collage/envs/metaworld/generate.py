"""Scripted-expert demonstrations for Meta-World tasks, one robomimic HDF5 file per task.

Attempt k of a task runs the expert from the start state of seed `demo_seed(S, k)`; a
task keeps the first N successful attempts in k order, so the result does not depend on
how many workers ran or in which order they finished. Each kept episode ends
`post_success_steps` steps after the simulator first reports success. A task's file is
written in one go (temporary name, then rename) once its N demos exist; a rerun skips
tasks whose file is there with the same settings.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from collage.atomic import make_dir
from collage.envs.metaworld.tasks import INSTRUCTIONS, demo_seed, env_name
from collage.envs.metaworld.workers import JobRunner, WorkerCache
from collage.errors import UserError
from collage.progress import bar as progress_bar

log = logging.getLogger(__name__)

GENERATOR = "collage.envs.metaworld"
ROBOMIMIC_GYM_ENV_TYPE = 2  # robomimic's EnvType.GYM_TYPE


@dataclass(frozen=True)
class GenerateConfig:
    """What `generate_demos` makes. `workers=0` runs everything in this process."""

    out: Path
    tasks: tuple[str, ...]
    demos: int = 10
    image_size: int = 128
    seed: int = 0
    workers: int = 1
    camera: str = "corner"
    render: bool = True
    post_success_steps: int = 10
    max_steps: int = 500
    max_attempts_per_demo: int = 10

    def __post_init__(self) -> None:
        if self.demos < 1:
            raise UserError(f"--demos: must be >= 1, got {self.demos}")
        if not 16 <= self.image_size <= 1024:
            raise UserError(f"--image-size: must be in [16, 1024], got {self.image_size}")
        if self.workers < 0:
            raise UserError(f"--workers: must be >= 0, got {self.workers}")
        if not 1 <= self.max_steps <= 10_000:
            raise UserError(f"max_steps: must be in [1, 10000], got {self.max_steps}")
        if self.post_success_steps < 0:
            raise UserError(f"post_success_steps: must be >= 0, got {self.post_success_steps}")
        if not self.tasks:
            raise UserError("tasks: none given")
        from collage.envs.metaworld.cameras import check_camera

        check_camera(self.camera)
        demo_seed(self.seed, 0)  # validates the seed range

    def settings(self) -> dict[str, Any]:
        """What a finished file must match for a rerun to skip its task."""
        return {
            "demos": self.demos,
            "image_size": self.image_size if self.render else None,
            "camera": self.camera if self.render else None,
            "render": self.render,
            "seed": self.seed,
            "post_success_steps": self.post_success_steps,
            "max_steps": self.max_steps,
        }


@dataclass(frozen=True)
class DemoJob:
    task: str
    attempt: int
    seed: int
    camera: str
    image_size: int
    render: bool
    post_success_steps: int
    max_steps: int


@dataclass
class DemoResult:
    success: bool
    steps: int
    success_step: int
    rand_vec: np.ndarray
    arrays: dict[str, np.ndarray] = field(default_factory=dict)


def run_demo(job: DemoJob, cache: WorkerCache) -> DemoResult:
    """Roll out the expert from `job.seed`; return its arrays if it succeeded."""
    sim = cache.sim(job.task)
    rig = (
        cache.rig(job.task, job.camera, job.image_size, depth=True, mask=True)
        if job.render
        else None
    )
    obs, rand_vec = sim.reset(job.seed, job.max_steps)
    states, actions, rgbs, depths, masks = [], [], [], [], []
    success_step = -1
    for t in range(job.max_steps):
        if rig is not None:
            frame = rig.frame()
            rgbs.append(frame.rgb)
            depths.append(frame.depth)
            masks.append(frame.mask)
        action = sim.expert_action(obs)
        states.append(obs.astype(np.float32))
        actions.append(action)
        obs, success, truncated = sim.step(action)
        if success and success_step < 0:
            success_step = t
        if success_step >= 0 and t >= success_step + job.post_success_steps:
            break
        if truncated:
            break
    steps = len(actions)
    if success_step < 0:
        return DemoResult(False, steps, -1, rand_vec)
    arrays = {"state": np.stack(states), "actions": np.stack(actions)}
    if rig is not None:
        arrays["rgb"] = np.stack(rgbs)
        arrays["depth"] = np.stack(depths)
        arrays["mask"] = np.stack(masks)
        arrays["intrinsics"] = rig.intrinsics
        arrays["extrinsics"] = rig.extrinsics
    return DemoResult(True, steps, success_step, rand_vec, arrays)


def to_episode(job: DemoJob, result: DemoResult) -> Any:
    """The `collage.data.Episode` of one successful attempt."""
    from collage.data import Camera, Episode, Provenance

    a = result.arrays
    state = a["state"]
    key = f"{job.task}_seed{job.seed}"
    cameras = {}
    if "rgb" in a:
        cameras[job.camera] = Camera(
            rgb=a["rgb"],
            depth=a["depth"],
            segmentation=a["mask"],
            intrinsics=a["intrinsics"],
            extrinsics=a["extrinsics"],
        )
    return Episode(
        key=key,
        instruction=INSTRUCTIONS[job.task],
        actions=a["actions"].astype(np.float32),
        ee_pos=state[:, :3].copy(),
        low_dim={"state": state, "gripper": state[:, 3:4].copy()},
        cameras=cameras,
        provenance=Provenance(
            source=f"metaworld:{env_name(job.task)}", episode_key=key, task=job.task
        ),
        attrs={
            "success": True,
            "seed": int(job.seed),
            "attempt": int(job.attempt),
            "success_step": int(result.success_step),
            # The object and goal positions this seed drew (Meta-World's rand_vec).
            "task_variation": json.dumps([round(float(x), 6) for x in result.rand_vec]),
        },
    )


def env_meta(task: str, config: GenerateConfig) -> dict[str, Any]:
    """robomimic-style env_args for a task's file; carries the generation settings."""
    from importlib.metadata import version

    return {
        "env_name": env_name(task),
        "type": ROBOMIMIC_GYM_ENV_TYPE,
        "env_kwargs": {
            "generator": GENERATOR,
            "metaworld_version": version("metaworld"),
            "goal_observable": True,
            **config.settings(),
        },
    }


def write_task_file(path: Path, episodes: list[Any], meta: dict[str, Any]) -> Path:
    """The one place a task's demos reach disk (atomically, via the project writer)."""
    from collage.data import write_robomimic

    return write_robomimic(path, episodes, env_meta=meta)


def task_path(out: Path, task: str) -> Path:
    return out / f"{task}.hdf5"


def finished(path: Path, config: GenerateConfig) -> bool:
    """True if `path` is a finished file made with `config`'s settings.

    A file made with other settings is a `UserError`: it is never silently replaced.
    """
    if not path.exists():
        return False
    import h5py

    try:
        with h5py.File(path, "r") as f:
            meta = json.loads(f["data"].attrs["env_args"])
            n = sum(1 for k in f["data"] if k.startswith("demo_"))
    except (OSError, KeyError, ValueError) as err:
        raise UserError(f"{path}: exists but is not a readable demo file ({err})") from err
    kwargs = meta.get("env_kwargs", {})
    want = config.settings()
    got = {k: kwargs.get(k) for k in want}
    if kwargs.get("generator") != GENERATOR or got != want or n != config.demos:
        diff = ", ".join(f"{k}={got[k]!r} (want {want[k]!r})" for k in want if got[k] != want[k])
        raise UserError(
            f"{path}: exists with other settings ({diff or f'{n} demos'}); "
            "choose another --out or remove the file"
        )
    return True


@dataclass
class _TaskState:
    task: str
    next_attempt: int = 0
    in_flight: int = 0
    failures: int = 0
    successes: dict[int, tuple[DemoJob, DemoResult]] = field(default_factory=dict)


@dataclass
class GenerateReport:
    written: list[Path] = field(default_factory=list)
    skipped: list[Path] = field(default_factory=list)
    attempts: dict[str, int] = field(default_factory=dict)
    steps: int = 0  # simulator steps of kept demos


def generate_demos(config: GenerateConfig) -> GenerateReport:
    """Make `config.demos` successful expert demos per task; one HDF5 file per task."""
    out = Path(config.out).expanduser()
    if out.exists() and not out.is_dir():
        raise UserError(f"--out: {out} is not a directory")
    make_dir(out)
    report = GenerateReport()
    todo: list[str] = []
    for task in config.tasks:
        path = task_path(out, task)
        if finished(path, config):
            log.info("%s: finished already, skipped", path)
            report.skipped.append(path)
        else:
            todo.append(task)
    if not todo:
        return report
    max_attempts = config.max_attempts_per_demo * config.demos + 10
    queue = list(todo)
    open_tasks: list[_TaskState] = []
    bar = progress_bar(
        total=len(todo) * config.demos, desc="metaworld demos", unit="demo", disable=None
    )
    with bar, JobRunner(run_demo, workers=config.workers, render=config.render) as runner:

        def submit_more() -> None:
            while runner.pending < runner.capacity:
                state = next(
                    (s for s in open_tasks if len(s.successes) + s.in_flight < config.demos), None
                )
                if state is None:
                    if not queue:
                        return
                    state = _TaskState(queue.pop(0))
                    open_tasks.append(state)
                if state.next_attempt >= max_attempts:
                    raise UserError(
                        f"{state.task}: the scripted expert succeeded in only "
                        f"{len(state.successes)} of {state.next_attempt} attempts; "
                        "lower --demos for this task"
                    )
                job = DemoJob(
                    task=state.task,
                    attempt=state.next_attempt,
                    seed=demo_seed(config.seed, state.next_attempt),
                    camera=config.camera,
                    image_size=config.image_size,
                    render=config.render,
                    post_success_steps=config.post_success_steps,
                    max_steps=config.max_steps,
                )
                state.next_attempt += 1
                state.in_flight += 1
                runner.submit(job)

        submit_more()
        while runner.pending:
            for job, result in runner.results():
                state = next(s for s in open_tasks if s.task == job.task)
                state.in_flight -= 1
                if result.success:
                    state.successes[job.attempt] = (job, result)
                    bar.update(1)
                else:
                    state.failures += 1
                    log.info("%s: seed %d failed after %d steps", job.task, job.seed, result.steps)
                if len(state.successes) == config.demos and state.in_flight == 0:
                    open_tasks.remove(state)
                    kept = [state.successes[k] for k in sorted(state.successes)]
                    episodes = [to_episode(j, r) for j, r in kept]
                    path = write_task_file(
                        task_path(out, state.task), episodes, env_meta(state.task, config)
                    )
                    report.written.append(path)
                    report.attempts[state.task] = state.next_attempt
                    report.steps += sum(r.steps for _, r in kept)
                    bar.set_postfix_str(f"{state.task} done ({state.failures} failed)")
            submit_more()
    return report
