"""The local backend: a pool of worker processes on this machine, packed by the stages'
declared resources; a worker that dies is replaced and its stage retried."""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import sys
import traceback
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from collage.errors import UserError
from collage.experiment.executors.driver import Backend, Capacity, Completion
from collage.experiment.executors.task import Task, execute
from collage.experiment.graph import Node, Resources
from collage.progress import Report

log = logging.getLogger(__name__)


def available_cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def visible_gpus() -> int:
    """CUDA devices this process may use (imports torch only when a stage asks for one)."""
    import torch

    return torch.cuda.device_count() if torch.cuda.is_available() else 0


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
