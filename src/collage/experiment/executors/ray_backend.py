"""The Ray backend: each stage a task on a Ray cluster, with the stage store on storage
every node sees (named ray_backend so that it never shadows the `ray` package)."""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterator, Mapping
from typing import Any

from collage.errors import ResumableError, UserError
from collage.experiment.executors.driver import Backend, Capacity, Completion
from collage.experiment.executors.task import PROGRESS_FILE, Task, execute, read_progress_file
from collage.experiment.graph import Node, Resources
from collage.experiment.store import StageStore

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
