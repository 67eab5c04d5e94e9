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
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import sys
import time
import traceback
from collections import Counter
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from collage.cputime import cpu_seconds
from collage.errors import ResumableError, UserError
from collage.experiment.graph import Graph, Label, Node, Resources, Stage
from collage.experiment.store import StageOutput, StageStore
from collage.progress import Report, Sink, reporting

log = logging.getLogger(__name__)

EXECUTORS = ("inline", "local", "ray")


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


# --- the driver loop -------------------------------------------------------------------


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


def machine_memory_gb() -> float:
    return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE") / 2**30


def available_cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def visible_gpus() -> int:
    """CUDA devices this process may use (imports torch only when a stage asks for one)."""
    import torch

    return torch.cuda.device_count() if torch.cuda.is_available() else 0


# --- inline ------------------------------------------------------------------------------


class InlineBackend(Backend):
    """One stage at a time, in this process."""

    def __init__(self) -> None:
        self._done: list[Completion] = []

    def fits(self, res: Resources, running: Mapping[str, Node]) -> bool:
        return not running

    def start(self, node: Node, task: Task) -> None:
        try:
            out = execute(task, lambda rep: self.on_progress(task.key, rep))
            self._done.append(Completion(task.key, output=out))
        except UserError as err:
            self._done.append(Completion(task.key, user_error=str(err)))

    def wait(self) -> list[Completion]:
        out, self._done = self._done, []
        return out


# --- local process pool ------------------------------------------------------------------------


@dataclass(frozen=True)
class Progress:
    """A pool worker's message between a task's start and its Completion."""

    key: str
    report: Report


@dataclass(frozen=True)
class LogLine:
    """A log record of a pool worker's task, formatted (the driver shows it above the
    stage lines instead of the worker writing into the shared terminal)."""

    key: str
    text: str


class _Pipe:
    """A worker's end of its pipe, shared by progress, log records (from any thread of
    the stage) and the task's reply."""

    def __init__(self, conn: Any) -> None:
        import threading

        self.conn = conn
        self.key = ""  # the task running now
        self._lock = threading.Lock()

    def send(self, msg: Any) -> bool:
        with self._lock:
            try:
                self.conn.send(msg)
                return True
            except (BrokenPipeError, OSError):
                return False

    def progress(self, rep: Report) -> None:
        self.send(Progress(self.key, rep))


class _PipeLog(logging.Handler):
    """Log records of a worker: up the pipe while a task runs, else to stderr."""

    def __init__(self, pipe: _Pipe) -> None:
        super().__init__()
        self.pipe = pipe
        self.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))

    def emit(self, record: logging.LogRecord) -> None:
        text = self.format(record)
        if not (self.pipe.key and self.pipe.send(LogLine(self.pipe.key, text))):
            sys.stderr.write(text + "\n")


def _worker_main(conn: Any, log_level: int = logging.WARNING) -> None:
    """A pool worker: run tasks from the pipe until told to stop or the parent is gone;
    a task's progress and log records (at the driver's level) go up the same pipe
    before its Completion."""
    _die_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C
    # The parent's terminate() unwinds the stage and exits normally, so multiprocessing's
    # finalizers release what the stage made (tqdm's semaphores: no "leaked semaphore"
    # warning at the end of a failed run).
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(128 + signal.SIGTERM))
    pipe = _Pipe(conn)
    root = logging.getLogger()
    root.addHandler(_PipeLog(pipe))
    root.setLevel(log_level)
    while True:
        try:
            task = conn.recv()
        except (EOFError, OSError):
            return
        if task is None:
            return
        pipe.key = task.key
        try:
            reply = Completion(task.key, output=execute(task, pipe.progress))
        except UserError as err:
            reply = Completion(task.key, user_error=str(err))
        except SystemExit:
            raise
        except BaseException as err:  # a bug: the traceback travels to the parent
            reply = Completion(
                task.key, error=f"{type(err).__name__}: {err}\n{traceback.format_exc()}"
            )
        pipe.key = ""
        if not pipe.send(reply):
            return


def exit_text(code: int | None) -> str:
    """A process's end in words: "killed by SIGKILL", "exit code 1"."""
    if code is None:
        return "exit code unknown"
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit code {code}"


def _die_with_parent() -> None:
    """Linux: this worker gets SIGKILL when its parent dies (a killed run leaves no
    orphans building stages nobody waits for)."""
    with contextlib.suppress(Exception):
        import ctypes

        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
        if os.getppid() == 1:
            os._exit(1)


@dataclass(eq=False)
class _Worker:
    process: Any
    conn: Any
    key: str = ""  # the task it is running


class LocalBackend(Backend):
    """Worker processes on this machine, packed by the stages' declared resources."""

    def __init__(self, cpus: int = 0, memory_gb: float = 0.0) -> None:
        import multiprocessing as mp

        self.capacity = Capacity(float(cpus or available_cpus()), memory_gb, 0.0)
        self._ctx = mp.get_context("spawn")
        self._workers: list[_Worker] = []
        self._gpus_checked = False

    def fits(self, res: Resources, running: Mapping[str, Node]) -> bool:
        if res.gpus and not self._gpus_checked:
            gpus = visible_gpus()
            if gpus == 0:
                raise UserError(
                    "a stage asks for a GPU (a CUDA [run].device or "
                    "[features.*].device, or [resources.*].gpus) but no CUDA "
                    "device is visible here; set those to cpu / 0, or run where "
                    "one is"
                )
            self.capacity = Capacity(self.capacity.cpus, self.capacity.memory_gb, float(gpus))
            self._gpus_checked = True
        return self.capacity.fits(res, running)

    def _idle_worker(self) -> _Worker:
        for w in self._workers:
            if not w.key and w.process.is_alive():
                return w
        parent, child = self._ctx.Pipe()
        level = logging.getLogger().getEffectiveLevel()  # -v reaches the workers
        proc = self._ctx.Process(
            target=_worker_main, args=(child, level), name="collage-stage", daemon=False
        )
        proc.start()
        child.close()
        worker = _Worker(proc, parent)
        self._workers.append(worker)
        return worker

    def start(self, node: Node, task: Task) -> None:
        worker = self._idle_worker()
        worker.key = task.key
        worker.conn.send(task)

    def wait(self) -> list[Completion]:
        from multiprocessing.connection import wait

        busy = [w for w in self._workers if w.key]
        handles: dict[Any, _Worker] = {}
        for w in busy:
            handles[w.conn] = w
            handles[w.process.sentinel] = w
        out: list[Completion] = []
        while not out:
            for h in wait(list(handles)):
                w = handles[h]
                if w.key:  # (not when both its pipe and its sentinel fired)
                    self._receive(w, h is w.conn, out)
        return out

    def _receive(self, w: _Worker, readable: bool, out: list[Completion]) -> None:
        """One message from a busy worker: progress, its completion, or its death."""
        while True:
            try:
                reply = w.conn.recv() if readable else None
            except (EOFError, OSError):
                reply = None
            if isinstance(reply, Progress | LogLine):
                if isinstance(reply, Progress):
                    self.on_progress(reply.key, reply.report)
                else:
                    self.on_log(reply.key, reply.text)
                if readable := w.conn.poll():
                    continue
                return  # (if it died meanwhile, its sentinel says so next)
            if reply is None:  # the process died mid-stage
                w.process.join(timeout=5)  # its pipe closes a moment before its exit code
                how = exit_text(w.process.exitcode)
                log.warning("stage worker %s died (%s)", w.process.pid, how)
                out.append(Completion(w.key, lost=True, exit=how))
                self._discard(w)
            else:
                out.append(reply)
            w.key = ""
            return

    def _discard(self, w: _Worker) -> None:
        with contextlib.suppress(Exception):
            w.conn.close()
        w.process.join(timeout=5)
        self._workers.remove(w)

    def close(self, terminate: bool) -> None:
        for w in list(self._workers):
            if terminate and w.process.is_alive():
                w.process.terminate()
            else:
                with contextlib.suppress(Exception):
                    w.conn.send(None)
        for w in list(self._workers):
            w.process.join(timeout=10)
            if w.process.is_alive():
                w.process.kill()
                w.process.join()
            with contextlib.suppress(Exception):
                w.conn.close()
        self._workers.clear()


# --- Ray -------------------------------------------------------------------------------------


RAY_INSTALL = "the ray executor needs Ray: pip install -e '.[ray]' (or pip install 'ray>=2.9')"


def ray_cluster_lost(ray: Any) -> tuple[type[BaseException], ...]:
    """What means the cluster is gone (the local raylet, the GCS, the objects' owner): the
    run stops with one line, and the stages finished so far are in the store."""
    ex = ray.exceptions
    return (
        ex.LocalRayletDiedError,
        ex.RaySystemError,
        ex.RpcError,
        ex.ObjectLostError,
        ConnectionError,
    )


class RayBackend(Backend):
    """Tasks on a Ray cluster: `address` "" connects to the running cluster (RAY_ADDRESS,
    or one started with `ray start`, or the one this process already joined), "local"
    starts a private instance for this run."""

    def __init__(self, address: str = "", retries: int = 2) -> None:
        try:
            import ray
        except ImportError:
            raise UserError(RAY_INSTALL) from None
        self._ray = ray
        self._lost = ray_cluster_lost(ray)
        if not ray.is_initialized():
            self._init(address)
        res = ray.cluster_resources()
        self.capacity = Capacity(float(res.get("CPU", 1)), 0.0, float(res.get("GPU", 0)))
        self._remote = ray.remote(max_retries=retries, retry_exceptions=False)(_ray_execute)
        self._refs: dict[Any, str] = {}
        # Progress: each running task's report file, found in its attempt folder.
        self._where: dict[str, tuple[StageStore, str]] = {}
        self._seen: dict[str, float] = {}

    def _init(self, address: str) -> None:
        """Start or join the cluster with Ray's own output kept back: its retry warnings
        (tens of seconds of them for an unreachable address) would bury our one line;
        they are shown only when the connection succeeds."""
        import logging as py_logging

        ray = self._ray
        if address == "local":  # not captured: the processes it starts would inherit it
            ray.init(include_dashboard=False, log_to_driver=False, logging_level=py_logging.WARNING)
            return
        with _captured_stderr() as noise:
            try:
                ray.init(
                    address=address or "auto", log_to_driver=False, logging_level=py_logging.WARNING
                )
            except (ConnectionError, TimeoutError) as err:
                raise UserError(
                    f"[run].ray_address {address or 'auto'!r}: no Ray cluster to connect "
                    f"to ({err}); start one with `ray start --head`, or set ray_address = "
                    "'local' to start one for this run"
                ) from None
        if text := "".join(noise):
            sys.stderr.write(text)

    def _cluster_lost(self, err: BaseException) -> ResumableError:
        what = " ".join(str(err).split())[:300] or type(err).__name__
        return ResumableError(
            f"the Ray cluster was lost mid-run ({type(err).__name__}: {what}); the stages "
            "finished so far are kept: rerun the same command to resume"
        )

    def fits(self, res: Resources, running: Mapping[str, Node]) -> bool:
        if res.gpus > self.capacity.gpus:
            raise UserError(
                f"a stage asks for {res.gpus} GPU(s); the Ray cluster has {self.capacity.gpus:g}"
            )
        return self.capacity.fits(res, running)

    def start(self, node: Node, task: Task) -> None:
        r = task.resources
        opts: dict[str, Any] = {"num_cpus": r.threads, "num_gpus": r.gpus}
        if r.memory_gb:
            opts["memory"] = int(r.memory_gb * 2**30)
        try:
            self._refs[self._remote.options(**opts).remote(task)] = task.key
        except self._lost as err:
            raise self._cluster_lost(err) from None
        self._where[task.key] = (StageStore(task.store_root), node.kind)

    def wait(self) -> list[Completion]:
        ray = self._ray
        done: list[Any] = []
        while not done:
            try:
                done, _ = ray.wait(list(self._refs), num_returns=1, timeout=RAY_POLL_S)
            except self._lost as err:
                raise self._cluster_lost(err) from None
            self._poll_progress()
        out = []
        for ref in done:
            key = self._refs.pop(ref)
            self._where.pop(key, None)
            self._seen.pop(key, None)
            try:
                out.append(ray.get(ref))
            except ray.exceptions.RayTaskError as err:
                out.append(Completion(key, error=str(err)))
            except (ray.exceptions.WorkerCrashedError, ray.exceptions.NodeDiedError) as err:
                out.append(Completion(key, error=f"worker lost after Ray's retries: {err}"))
            except self._lost as err:
                raise self._cluster_lost(err) from None
        return out

    def _poll_progress(self) -> None:
        """Report what the running tasks' progress files say, when they changed."""
        for key, (store, kind) in self._where.items():
            for attempt in store.attempts(kind, key):
                path = attempt.path / PROGRESS_FILE
                with contextlib.suppress(OSError):
                    stamp = path.stat().st_mtime
                    if stamp != self._seen.get(key):
                        self._seen[key] = stamp
                        rep = read_progress_file(path)
                        if rep is not None:
                            self.on_progress(key, rep)

    def close(self, terminate: bool) -> None:
        if terminate:
            for ref in self._refs:
                with contextlib.suppress(Exception):
                    self._ray.cancel(ref, force=True)
        self._refs.clear()


@contextlib.contextmanager
def _captured_stderr() -> Iterator[list[str]]:
    """File descriptor 2 (Python's and native code's writes alike) goes to a temporary
    file inside the block; the list it yields then holds what was written."""
    import tempfile

    sys.stderr.flush()
    saved = os.dup(2)
    out: list[str] = []
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            yield out
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            out.append(tmp.read().decode(errors="replace"))


RAY_POLL_S = 2.0  # how often the driver reads running Ray tasks' progress files


def _ray_execute(task: Task) -> Completion:
    try:
        return Completion(task.key, output=execute(task, progress_file=True))
    except UserError as err:
        return Completion(task.key, user_error=str(err))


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


def output_path(store: StageStore, node: Node) -> Path:
    return store.final_dir(node.kind, node.key)
