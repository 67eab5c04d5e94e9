"""Executors: run a stage graph's ready nodes in this process, a local pool, or Ray.

One driver loop (`run_graph`) serves all three: it takes every node whose inputs are
done, reuses it if the store has it, else starts it on the backend when the backend has
room (highest priority first: the longest chain of work after it), and collects
completions. Backends:

  inline  one stage at a time in this process (debugging; `pdb` works)
  local   a pool of worker processes on this machine (the default); each stage declares
          threads, memory and GPUs, and the pool packs them onto `[run].cpus` cores.
          Workers are ordinary (non-daemonic) processes, so stages may start their own
          simulator or training processes. A worker that dies (kill -9, out of memory)
          is replaced and its stage retried, resuming from its attempt folder.
  ray     tasks on an existing Ray cluster (`num_cpus`/`num_gpus` from the resources);
          the stage store must be on storage every node sees. Ray retries a task whose
          worker died; the store makes concurrent or repeated attempts safe.

Every backend runs a stage through `execute`, with the same thread limits, so results do
not depend on the executor.

Modules: `task` (one stage in this process), `driver` (the loop and the backend
interface), one module per backend (`inline`, `local`, `ray_backend`).
"""

from __future__ import annotations

from collage.errors import UserError
from collage.experiment.executors.driver import (
    Backend,
    Capacity,
    Completion,
    Event,
    StageFailed,
    run_graph,
)
from collage.experiment.executors.inline import InlineBackend
from collage.experiment.executors.local import LocalBackend
from collage.experiment.executors.ray_backend import RayBackend, ray_cluster_lost
from collage.experiment.executors.task import Task, execute, task_of

__all__ = [
    "EXECUTORS",
    "Backend",
    "Capacity",
    "Completion",
    "Event",
    "InlineBackend",
    "LocalBackend",
    "RayBackend",
    "StageFailed",
    "Task",
    "execute",
    "make_backend",
    "ray_cluster_lost",
    "run_graph",
    "task_of",
]

EXECUTORS = ("inline", "local", "ray")


def make_backend(
    executor: str, *, cpus: int = 0, memory_gb: float = 0.0, ray_address: str = "", retries: int = 2
) -> Backend:
    if executor == "inline":
        return InlineBackend()
    if executor == "local":
        return LocalBackend(cpus, memory_gb)
    if executor == "ray":
        return RayBackend(ray_address, retries)
    raise UserError(f"[run].executor: must be one of {', '.join(EXECUTORS)}, got {executor!r}")
