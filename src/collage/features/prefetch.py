"""A background thread that prepares model inputs (decode, resize, flow, point clouds) a
few batches ahead of the model, so the main thread's forward passes never wait on them:
the embedding store's loop (`collage.features.store`) reads its batches from one."""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable, Iterable, Iterator
from typing import Any


class Prefetcher:
    """Runs `make(shard)` for each of `shards` in a background thread, at most `depth`
    batches ahead; iterating yields ("batch", shard, batch) for each batch and
    ("end", shard, None) after each shard's last, and re-raises what the thread raised."""

    def __init__(self, make: Callable[[int], Iterable[Any]], shards: list[int], depth: int) -> None:
        self._q: queue.Queue[tuple[str, int, Any]] = queue.Queue(maxsize=max(1, depth))
        self._stop = threading.Event()
        self._thread = threading.Thread(
            target=self._run, args=(make, shards), name="collage-prefetch", daemon=True
        )
        self._thread.start()

    def _put(self, item: tuple[str, int, Any]) -> bool:
        while not self._stop.is_set():
            try:
                self._q.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def _run(self, make: Callable[[int], Iterable[Any]], shards: list[int]) -> None:
        try:
            for s in shards:
                for units in make(s):
                    if not self._put(("batch", s, units)):
                        return
                if not self._put(("end", s, None)):
                    return
        except BaseException as err:  # handed to the main thread, which re-raises
            self._put(("error", -1, err))

    def __iter__(self) -> Iterator[tuple[str, int, Any]]:
        while True:
            kind, s, payload = self._q.get()
            if kind == "error":
                raise payload
            yield kind, s, payload

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=10)
