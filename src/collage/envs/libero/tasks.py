"""LIBERO suites and tasks: names, instructions, official init states, step limits.

Task names are LIBERO's (the BDDL file stems, e.g. `KITCHEN_SCENE3_turn_on_the_stove_and_put_
the_moka_pot_on_it`); the official datasets are `<task>_demo.hdf5`. A task's instruction is
the `(:language ...)` of its BDDL file, which is what LIBERO writes into each dataset's
`problem_info.language_instruction` and so what the readers give a policy in training.

Step limits are the ones the field evaluates LIBERO with (OpenVLA's evaluation, a little
above each suite's longest training demo): they count policy steps, after the settle
steps (`SETTLE_STEPS` no-op steps with the gripper open, which let dropped objects come to
rest, as that evaluation does).

Nothing here imports robosuite or mujoco: configs are checked without a simulator.
"""

from __future__ import annotations

import contextlib
import io
import re
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np

from collage.envs.libero.install import configure, libero_root, require
from collage.errors import UserError

SUITES: tuple[str, ...] = (
    "libero_spatial",
    "libero_object",
    "libero_goal",
    "libero_10",
    "libero_90",
)
MAX_STEPS: dict[str, int] = {
    "libero_spatial": 220,
    "libero_object": 280,
    "libero_goal": 300,
    "libero_10": 520,
    "libero_90": 400,
}
SETTLE_STEPS = 10
SETTLE_ACTION = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0)  # no motion, gripper open
ACTION_DIM = 7
DEMO_SUFFIX = "_demo"


@dataclass(frozen=True)
class LiberoTask:
    """One task of a suite; `index` is its position in LIBERO's (default) task order."""

    suite: str
    index: int
    name: str
    instruction: str
    bddl_file: Path

    @property
    def max_steps(self) -> int:
        return MAX_STEPS[self.suite]


def check_suite(suite: str) -> str:
    key = suite.strip().lower()
    if key not in SUITES:
        raise UserError(f"suite {suite!r}: not a LIBERO suite (choose from {', '.join(SUITES)})")
    return key


_LANGUAGE = re.compile(r"\(\s*:language\s+([^()]*)\)")


def bddl_instruction(text: str) -> str:
    """The `(:language ...)` of a BDDL problem, tokenised as LIBERO's parser does it."""
    text = re.sub(r";.*$", "", text, flags=re.MULTILINE).lower()
    m = _LANGUAGE.search(text)
    return " ".join(m.group(1).split()) if m else ""


def normalize_instruction(text: str) -> str:
    return " ".join(text.lower().replace(".", " ").split())


@cache
def _benchmark(suite: str):  # type: ignore[no-untyped-def]
    configure()
    from libero.libero import benchmark

    with contextlib.redirect_stdout(io.StringIO()):  # it prints the task order
        return benchmark.get_benchmark_dict()[suite]()


@cache
def suite_tasks(suite: str) -> tuple[LiberoTask, ...]:
    """The tasks of a suite in LIBERO's order (raises `UserError` if LIBERO is missing)."""
    suite = check_suite(suite)
    require()
    root = libero_root()
    assert root is not None
    bench = _benchmark(suite)
    out = []
    for i in range(bench.get_num_tasks()):
        t = bench.get_task(i)
        bddl = root / "bddl_files" / t.problem_folder / t.bddl_file
        out.append(LiberoTask(suite, i, t.name, bddl_instruction(bddl.read_text()), bddl))
    return tuple(out)


def get_task(suite: str, name: str) -> LiberoTask:
    """A task of `suite` by its LIBERO name (or `<name>_demo`, or its index as a string)."""
    tasks = suite_tasks(suite)
    key = name.strip()
    key = key[: -len(DEMO_SUFFIX)] if key.endswith(DEMO_SUFFIX) else key
    for t in tasks:
        if t.name == key or str(t.index) == key:
            return t
    raise UserError(
        f"task {name!r}: not a task of {suite} ({len(tasks)} tasks, e.g. {tasks[0].name})"
    )


def match_task(
    suite: str, *, file: str | Path | None = None, instruction: str | None = None
) -> LiberoTask:
    """The task of `suite` a dataset belongs to: by file name (`<task>_demo.hdf5`), else by
    instruction; one line of `UserError` when nothing (or more than one task) matches."""
    tasks = suite_tasks(suite)
    if file is not None:
        stem = Path(file).stem
        stem = stem[: -len(DEMO_SUFFIX)] if stem.endswith(DEMO_SUFFIX) else stem
        for t in tasks:
            if t.name == stem:
                return t
    if instruction:
        want = normalize_instruction(instruction)
        hits = [t for t in tasks if normalize_instruction(t.instruction) == want]
        if len(hits) == 1:
            return hits[0]
        if len(hits) > 1:
            raise UserError(
                f"{file or 'dataset'}: instruction {instruction!r} is that of "
                f"{len(hits)} {suite} tasks ({', '.join(t.name for t in hits)}); name the file "
                "<task>_demo.hdf5 as LIBERO's datasets are"
            )
    what = [
        f"file name {Path(file).name!r}" if file is not None else "",
        f"instruction {instruction!r}" if instruction else "",
    ]
    raise UserError(
        f"{file or 'dataset'}: no {suite} task matches its "
        f"{' or '.join(w for w in what if w) or 'name'} (LIBERO's files are named "
        f"<task>_demo.hdf5, e.g. {tasks[0].name}_demo.hdf5)"
    )


def find_task(
    *,
    file: str | Path | None = None,
    instruction: str | None = None,
    suites: tuple[str, ...] = SUITES,
) -> LiberoTask:
    """`match_task` over several suites: the first suite with a match wins."""
    for suite in suites:
        try:
            return match_task(suite, file=file, instruction=instruction)
        except UserError:
            continue
    what = " or ".join(
        w
        for w in (
            f"file name {Path(file).name!r}" if file is not None else "",
            f"instruction {instruction!r}" if instruction else "",
        )
        if w
    )
    raise UserError(
        f"{file or 'dataset'}: no task of {', '.join(suites)} matches its {what or 'name'} "
        "(LIBERO's files are named <task>_demo.hdf5)"
    )


@cache
def init_states(suite: str, name: str) -> np.ndarray:
    """The task's official init states [N, S] float64 (LIBERO's `.pruned_init` file)."""
    task = get_task(suite, name)
    states = _benchmark(task.suite).get_task_init_states(task.index)
    out = np.asarray(states, dtype=np.float64)
    if out.ndim != 2 or not len(out):
        raise UserError(f"{task.name}: LIBERO's init states have shape {out.shape}")
    out.setflags(write=False)
    return out


SEED_STRIDE = 100_000
MAX_USER_SEED = 10_000


def episode_seed(seed: int, episode: int) -> int:
    """The seed of evaluation episode `episode` (the policy's global generators)."""
    if not 0 <= seed < MAX_USER_SEED:
        raise UserError(f"evaluate: seed must be in [0, {MAX_USER_SEED}), got {seed}")
    if not 0 <= episode < SEED_STRIDE:
        raise UserError(f"evaluate: at most {SEED_STRIDE} episodes per call")
    return seed * SEED_STRIDE + episode


def init_state_index(episode: int, n_states: int) -> int:
    """Episode i starts from init state i; past the last state it wraps around (i mod N)."""
    return episode % n_states
