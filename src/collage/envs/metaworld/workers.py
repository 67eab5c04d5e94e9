"""Run simulator jobs in worker processes (or in this process with workers=0).

Workers start fresh (forkserver where available, else spawn), so each sets MUJOCO_GL
before it imports mujoco. A worker keeps its last few envs and renderers between jobs:
building an env costs ~0.2 s and a GL context more, against ~0.05 s for a whole
unrendered episode.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import sys
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import Any, TypeVar

from collage.cputime import add_helper_cpu
from collage.envs.metaworld import gl
from collage.errors import UserError

J = TypeVar("J")
R = TypeVar("R")


class WorkerCache:
    """Envs and camera rigs by key, least recently used dropped first (and closed)."""

    def __init__(self, backend: str, capacity: int = 2) -> None:
        self.backend = backend
        self.capacity = capacity
        self._sims: OrderedDict[str, Any] = OrderedDict()
        self._rigs: OrderedDict[tuple[str, str, int, bool, bool], Any] = OrderedDict()

    def sim(self, task: str) -> Any:
        gl.import_mujoco(self.backend)
        from collage.envs.metaworld.sim import TaskSim

        if task in self._sims:
            self._sims.move_to_end(task)
            return self._sims[task]
        while len(self._sims) >= self.capacity:
            old_task, old = self._sims.popitem(last=False)
            for key in [k for k in self._rigs if k[0] == old_task]:
                self._rigs.pop(key).close()
            old.close()
        self._sims[task] = TaskSim.make(task)
        return self._sims[task]

    def rig(self, task: str, camera: str, size: int, *, depth: bool, mask: bool) -> Any:
        gl.check_can_render(self.backend)
        from collage.envs.metaworld.render import CameraRig

        key = (task, camera, int(size), depth, mask)
        if key in self._rigs:
            return self._rigs[key]
        sim = self.sim(task)
        try:
            rig = CameraRig(sim.model, sim.data, camera, size, depth=depth, mask=mask)
        except UserError:
            raise
        except Exception as err:  # GL errors come as many types (EGLError, ImportError, ...)
            raise gl.RenderingUnavailable(
                f"rendering with MUJOCO_GL={self.backend} failed ({type(err).__name__}: {err}); "
                f"{gl.how_to_fix(self.backend)}"
            ) from err
        self._rigs[key] = rig
        return rig

    def close(self) -> None:
        for rig in self._rigs.values():
            rig.close()
        for sim in self._sims.values():
            sim.close()
        self._rigs.clear()
        self._sims.clear()


# The one per-process cache of a worker, set by its initializer; a worker process runs
# one job at a time, so nothing else touches it.
_WORKER_CACHE: WorkerCache | None = None


def _init_worker(render: bool) -> None:
    global _WORKER_CACHE
    # Ctrl-C reaches the whole process group; the parent handles it and shuts us down.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    backend = gl.configure_process(render=render, only_this_job=True)
    _WORKER_CACHE = WorkerCache(backend)


def _call(fn: Callable[[Any, WorkerCache], Any], job: Any) -> tuple[Any, float]:
    """Run one job in a worker; return its result and the CPU seconds it took there (a
    fork-server worker is not our child, so the parent's rusage never counts it)."""
    assert _WORKER_CACHE is not None, "worker not initialised"
    t0 = time.process_time()
    # A torch policy arrives inside the job (unpickling imports torch). Each worker runs a
    # small model per step: torch's default thread pool in every worker makes the
    # processes fight over the cores (10-16x slower steps seen), so one thread each.
    torch = sys.modules.get("torch")
    if torch is not None and torch.get_num_threads() != 1:
        torch.set_num_threads(1)
    result = fn(job, _WORKER_CACHE)
    return result, time.process_time() - t0


def _context() -> Any:
    methods = mp.get_all_start_methods()
    return mp.get_context("forkserver" if "forkserver" in methods else "spawn")


class JobRunner:
    """Submit jobs, collect results as they finish; `with JobRunner(...) as r:`."""

    def __init__(self, fn: Callable[[Any, WorkerCache], Any], *, workers: int, render: bool):
        if workers < 0:
            raise UserError(f"--workers: must be >= 0, got {workers}")
        self._fn = fn
        self._workers = workers
        self._render = render
        self._pool: ProcessPoolExecutor | None = None
        self._local: WorkerCache | None = None
        self._pending: dict[Future[Any], Any] = {}
        self._inline: list[tuple[Any, Any]] = []

    def __enter__(self) -> JobRunner:
        if self._workers == 0:
            self._local = WorkerCache(gl.configure_process(render=self._render))
        else:
            self._pool = ProcessPoolExecutor(
                max_workers=self._workers,
                mp_context=_context(),
                initializer=_init_worker,
                initargs=(self._render,),
            )
        return self

    def __exit__(self, *exc: object) -> None:
        if self._pool is not None:
            for fut in self._pending:
                fut.cancel()
            self._pool.shutdown(wait=True, cancel_futures=True)
        if self._local is not None:
            self._local.close()

    @property
    def capacity(self) -> int:
        """Jobs worth keeping in flight: two per worker."""
        return max(1, 2 * self._workers)

    @property
    def pending(self) -> int:
        return len(self._pending) + len(self._inline)

    def submit(self, job: Any) -> None:
        if self._pool is None:
            self._inline.append((job, None))
            return
        self._pending[self._pool.submit(_call, self._fn, job)] = job

    def results(self) -> Iterator[tuple[Any, Any]]:
        """(job, result) for jobs that finish next; at least one when any is pending."""
        if self._pool is None:
            assert self._local is not None
            if self._inline:
                job, _ = self._inline.pop(0)
                yield job, self._fn(job, self._local)
            return
        if not self._pending:
            return
        done, _ = wait(self._pending, return_when=FIRST_COMPLETED)
        for fut in done:
            result, cpu = fut.result()
            add_helper_cpu(cpu)
            yield self._pending.pop(fut), result


def run_all(
    fn: Callable[[J, WorkerCache], R], jobs: Iterable[J], *, workers: int, render: bool
) -> Iterator[tuple[J, R]]:
    """Run every job; yield (job, result) as each finishes (order not guaranteed)."""
    with JobRunner(fn, workers=workers, render=render) as runner:
        queue = list(jobs)
        while queue or runner.pending:
            while queue and runner.pending < runner.capacity:
                runner.submit(queue.pop(0))
            yield from runner.results()
