"""Run simulator jobs in worker processes (or in this process with workers=0).

Workers start fresh (forkserver where available, else spawn), so each sets MUJOCO_GL
before it imports mujoco. Each worker process holds one cache object (built by the
`cache` factory from the process's GL backend, closed at exit) that keeps its envs and
renderers between jobs: building an env costs far more than most jobs reuse it for.
Both simulators use this: Meta-World's cache is `collage.envs.metaworld.workers.
WorkerCache`, LIBERO's `collage.envs.libero.sim.LiberoCache`.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import Any, TypeVar

from collage.cputime import add_helper_cpu
from collage.envs import gl
from collage.errors import UserError

J = TypeVar("J")
R = TypeVar("R")


CacheFactory = Callable[[str], Any]

# The one per-process cache of a worker, set by its initializer; a worker process runs
# one job at a time, so nothing else touches it.
_WORKER_CACHE: Any = None


def _init_worker(render: bool, factory: CacheFactory) -> None:
    global _WORKER_CACHE
    # Ctrl-C reaches the whole process group; the parent handles it and shuts us down.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    # Mesa's llvmpipe renders with a thread per core by default; the workers are the
    # parallelism, and N workers x N render threads oversubscribe the cores (LIBERO, 2
    # workers on 2 cores: 10-35% more steps/s with one each; pixels identical).
    os.environ.setdefault("LP_NUM_THREADS", "1")
    backend = gl.configure_process(render=render, only_this_job=True)
    _WORKER_CACHE = factory(backend)


def _call(fn: Callable[[Any, Any], Any], job: Any) -> tuple[Any, float]:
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

    def __init__(
        self,
        fn: Callable[[Any, Any], Any],
        *,
        workers: int,
        render: bool,
        cache: CacheFactory,
    ) -> None:
        if workers < 0:
            raise UserError(f"--workers: must be >= 0, got {workers}")
        self._fn = fn
        self._workers = workers
        self._render = render
        self._factory = cache
        self._pool: ProcessPoolExecutor | None = None
        self._local: Any = None
        self._pending: dict[Future[Any], Any] = {}
        self._inline: list[tuple[Any, Any]] = []

    def __enter__(self) -> JobRunner:
        if self._workers == 0:
            self._local = self._factory(gl.configure_process(render=self._render))
        else:
            self._pool = ProcessPoolExecutor(
                max_workers=self._workers,
                mp_context=_context(),
                initializer=_init_worker,
                initargs=(self._render, self._factory),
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
    fn: Callable[[J, Any], R],
    jobs: Iterable[J],
    *,
    workers: int,
    render: bool,
    cache: CacheFactory,
) -> Iterator[tuple[J, R]]:
    """Run every job; yield (job, result) as each finishes (order not guaranteed)."""
    with JobRunner(fn, workers=workers, render=render, cache=cache) as runner:
        queue = list(jobs)
        while queue or runner.pending:
            while queue and runner.pending < runner.capacity:
                runner.submit(queue.pop(0))
            yield from runner.results()
