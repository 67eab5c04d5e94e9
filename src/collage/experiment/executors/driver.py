"""The driver loop (`run_graph`) every executor shares, the interface of a backend and the
capacity the local and Ray backends pack stages into."""

from __future__ import annotations

import sys
import time
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass

from collage.errors import UserError
from collage.experiment.executors.task import Task, task_of
from collage.experiment.graph import Graph, Node, Resources
from collage.experiment.store import StageOutput, StageStore
from collage.progress import Report


@dataclass(frozen=True)
class Event:
    """What happened: status is start, done (computed), cached (reused), retry, failed,
    progress (a running stage's bar moved: `progress` holds its report) or log (a pool
    worker's log record for the stage, in `message`)."""

    node: Node
    status: str
    seconds: float = 0.0
    done: int = 0
    total: int = 0
    running: tuple[Node, ...] = ()
    message: str = ""
    output: StageOutput | None = None  # for done and cached
    progress: Report | None = None  # for progress


@dataclass(frozen=True)
class Completion:
    key: str
    output: StageOutput | None = None
    user_error: str = ""  # a UserError's message
    error: str = ""  # a bug: exception and traceback
    lost: bool = False  # the worker died (kill -9, out of memory)
    exit: str = ""  # how a lost worker ended ("killed by SIGKILL", "exit code 1")


class StageFailed(RuntimeError):
    """A stage raised something other than a UserError (a bug); carries its traceback."""


class Backend:
    """Where tasks run. `fits` says whether a node may start now; `start` begins it;
    `wait` blocks until at least one running task completes, passing the running
    stages' progress reports to `on_progress(key, report)` meanwhile."""

    def on_progress(self, key: str, rep: Report) -> None:
        """Replaced by `run_graph` with its own."""

    def on_log(self, key: str, text: str) -> None:
        """A worker's log record (pool workers); `run_graph` with `on_event` replaces it."""
        sys.stderr.write(text + "\n")

    def __enter__(self) -> Backend:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close(terminate=exc[0] is not None)

    def close(self, terminate: bool) -> None: ...

    def fits(self, res: Resources, running: Mapping[str, Node]) -> bool:
        raise NotImplementedError

    def start(self, node: Node, task: Task) -> None:
        raise NotImplementedError

    def wait(self) -> list[Completion]:
        raise NotImplementedError


def run_graph(
    graph: Graph,
    store: StageStore,
    backend: Backend,
    *,
    on_event: Callable[[Event], None] | None = None,
    retries: int = 2,
) -> dict[str, StageOutput]:
    """Run (or reuse) every node of `graph`; return each node's output by key.

    (One loop over the scheduler's state — waiting, ready, running, retries — kept whole
    so that state is never passed between functions.)"""
    emit = on_event or (lambda e: None)
    waiting = {n.key: {dep.key for _, dep in n.inputs} for n in graph}
    after = graph.dependents()
    priority = graph.priorities()
    outputs: dict[str, StageOutput] = {}
    ready: list[Node] = [n for n in graph if not waiting[n.key]]
    running: dict[str, Node] = {}
    tries: Counter[str] = Counter()
    total = len(graph)
    started: dict[str, float] = {}

    def event(
        node: Node,
        status: str,
        seconds: float = 0.0,
        message: str = "",
        output: StageOutput | None = None,
        rep: Report | None = None,
    ) -> None:
        emit(
            Event(
                node,
                status,
                seconds,
                len(outputs),
                total,
                tuple(running.values()),
                message,
                output,
                rep,
            )
        )

    def moved(key: str, rep: Report) -> None:
        if key in running:
            event(running[key], "progress", time.perf_counter() - started[key], rep=rep)

    def logged(key: str, text: str) -> None:
        if key in running:
            event(running[key], "log", message=text)

    backend.on_progress = moved  # type: ignore[method-assign]
    if on_event is not None:
        backend.on_log = logged  # type: ignore[method-assign]

    def finish(node: Node, out: StageOutput) -> None:
        outputs[node.key] = out
        event(node, "cached" if out.cached else "done", out.seconds, output=out)
        for k in after[node.key]:
            waiting[k].discard(node.key)
            if not waiting[k]:
                ready.append(graph[k])

    with backend:
        while len(outputs) < total:
            # Reuse what the store has; finishing a node can make its dependents ready.
            reused = True
            while reused:
                reused = False
                for node in list(ready):
                    found = store.lookup(node.kind, node.key)
                    if found is not None:
                        ready.remove(node)
                        finish(node, found)
                        reused = True
            ready.sort(key=lambda n: -priority[n.key])
            # Start in priority order; when the first does not fit, wait for room rather
            # than let smaller stages overtake it forever.
            while ready and backend.fits(ready[0].resources, running):
                node = ready.pop(0)
                running[node.key] = node
                started[node.key] = time.perf_counter()
                event(node, "start")
                backend.start(node, task_of(node, store))
            if not running:
                if ready or len(outputs) == total:
                    continue
                raise RuntimeError("stage graph stalled: nothing ready, nothing running")
            for c in backend.wait():
                node = running.pop(c.key)
                if c.output is not None:
                    finish(node, c.output)
                elif c.lost and tries[c.key] < retries:
                    tries[c.key] += 1
                    event(
                        node,
                        "retry",
                        time.perf_counter() - started[c.key],
                        f"its worker died{f' ({c.exit})' if c.exit else ''}; retrying (it "
                        "resumes from its attempt folder)",
                    )
                    ready.append(node)
                else:
                    why = (
                        c.user_error
                        or c.error
                        or (
                            f"its worker died{f' ({c.exit})' if c.exit else ''} and retries ran out"
                        )
                    )
                    event(node, "failed", time.perf_counter() - started[c.key], why)
                    if c.user_error:
                        raise UserError(c.user_error)
                    raise StageFailed(f"stage {node.kind} ({node.label.text()}) failed: {why}")
    return outputs


# --- capacity shared by the local and Ray backends ------------------------------------------


@dataclass(frozen=True)
class Capacity:
    cpus: float
    memory_gb: float  # 0: not limited
    gpus: float

    def fits(self, res: Resources, running: Mapping[str, Node]) -> bool:
        """Whether `res` fits beside the running nodes; a node larger than the whole
        machine runs when it would run alone (it cannot get more)."""
        if not running:
            return True
        used = [n.resources for n in running.values()]
        return (
            sum(r.threads for r in used) + res.threads <= self.cpus
            and (
                not self.memory_gb
                or sum(r.memory_gb for r in used) + res.memory_gb <= self.memory_gb
            )
            and sum(r.gpus for r in used) + res.gpus <= self.gpus
        )
