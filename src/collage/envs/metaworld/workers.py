"""Meta-World's worker cache, and the shared job runner bound to it.

A worker keeps its last few envs and renderers between jobs: building an env costs
~0.2 s and a GL context more, against ~0.05 s for a whole unrendered episode. The process
pool itself is `collage.envs.workers`.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Iterable, Iterator
from typing import Any, TypeVar

from collage.envs import gl
from collage.envs.workers import JobRunner as _JobRunner
from collage.envs.workers import run_all as _run_all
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


class JobRunner(_JobRunner):
    """`collage.envs.workers.JobRunner` with Meta-World's `WorkerCache` in each worker."""

    def __init__(self, fn: Callable[[Any, WorkerCache], Any], *, workers: int, render: bool):
        super().__init__(fn, workers=workers, render=render, cache=WorkerCache)


def run_all(
    fn: Callable[[J, WorkerCache], R], jobs: Iterable[J], *, workers: int, render: bool
) -> Iterator[tuple[J, R]]:
    """Run every job; yield (job, result) as each finishes (order not guaranteed)."""
    return _run_all(fn, jobs, workers=workers, render=render, cache=WorkerCache)
