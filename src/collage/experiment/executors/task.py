"""One stage run in this process, the same under every backend: its task (what a worker
needs), its thread limits and its progress file."""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from collage.cputime import cpu_seconds
from collage.experiment.graph import Label, Node, Resources, Stage
from collage.experiment.store import StageOutput, StageStore
from collage.progress import Report, Sink, reporting


@dataclass(frozen=True)
class Task:
    """One node as a worker needs it: picklable, inputs named by (kind, key), not objects."""

    store_root: str
    stage: Stage
    key: str
    inputs: tuple[tuple[str, str, str], ...]  # (name, kind, key)
    resources: Resources
    label: Label


def task_of(node: Node, store: StageStore) -> Task:
    return Task(
        str(store.root),
        node.stage,
        node.key,
        tuple((name, dep.kind, dep.key) for name, dep in node.inputs),
        node.resources,
        node.label,
    )


PROGRESS_FILE = ".progress.json"  # a Ray stage's latest progress, in its attempt folder


def execute(task: Task, sink: Sink | None = None, *, progress_file: bool = False) -> StageOutput:
    """Run one task in this process (what every backend calls). Its bars report to `sink`,
    or with `progress_file` to PROGRESS_FILE in its attempt folder (for a driver on
    another machine to read); with neither they are silent."""
    store = StageStore(task.store_root)
    stage = task.stage
    inputs = {name: store.final_dir(kind, key) for name, kind, key in task.inputs}
    record = {
        "stage": stage.kind,
        "version": stage.version,
        "params": stage.params(),
        "threads": task.resources.threads,
        "inputs": {name: {"stage": kind, "key": key} for name, kind, key in task.inputs},
        "label": {k: v for k, v in vars(task.label).items()},
    }

    def build(work: Path) -> None:
        to = _file_sink(work / PROGRESS_FILE) if progress_file else sink or (lambda r: None)
        with reporting(to):
            stage.run(inputs, work)
        for name in (PROGRESS_FILE, f"{PROGRESS_FILE}.partial"):
            (work / name).unlink(missing_ok=True)  # not part of the stage's output

    with thread_limits(task.resources.threads):
        return store.build(stage.kind, task.key, build, record, cpu_clock=cpu_seconds)


def _file_sink(path: Path) -> Sink:
    """Reports written to `path`, replaced whole each time (a reader never sees half)."""
    import json
    from dataclasses import asdict

    def write(rep: Report) -> None:
        tmp = path.with_name(f"{path.name}.partial")
        with contextlib.suppress(OSError):
            tmp.write_text(json.dumps(asdict(rep)))
            os.replace(tmp, path)

    return write


def read_progress_file(path: Path) -> Report | None:
    import json

    try:
        return Report(**json.loads(path.read_text()))
    except (OSError, ValueError, TypeError):
        return None


_THREAD_ENV = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


@contextlib.contextmanager
def thread_limits(threads: int) -> Iterator[None]:
    """Pin torch, BLAS/OpenMP and numba to `threads` while a stage runs (and what they
    start later in it: the environment variables are read when those libraries load)."""
    import numba
    from threadpoolctl import threadpool_limits

    old_env = {k: os.environ.get(k) for k in _THREAD_ENV}
    os.environ.update({k: str(threads) for k in _THREAD_ENV})
    torch = sys.modules.get("torch")
    old_torch = torch.get_num_threads() if torch is not None else None
    if torch is not None:
        torch.set_num_threads(threads)
    old_numba = numba.get_num_threads()
    numba.set_num_threads(max(1, min(threads, numba.config.NUMBA_NUM_THREADS)))
    try:
        with threadpool_limits(threads):
            yield
    finally:
        numba.set_num_threads(old_numba)
        if torch is not None and old_torch is not None:
            torch.set_num_threads(old_torch)
        for k, v in old_env.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
