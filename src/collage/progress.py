"""Progress of long loops: one API whether a person runs a command or the executor runs a stage.

A loop calls `bar(...)` (or `track(...)`) where it would call tqdm. Outside a stage it is
tqdm, drawn as the caller asked. Inside `reporting(sink)` (the executor wraps every stage
in it) nothing is drawn: each bar's count, total, unit and rate go to `sink` as a `Report`,
at most every `INTERVAL_S` per bar, and the driver shows one line per running stage. A
process a stage starts (a simulator pool, a loader) inherits `COLLAGE_PROGRESS=off`, so its
own bars stay silent instead of writing into the shared terminal.
"""

from __future__ import annotations

import contextlib
import os
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any, TypeVar

ENV = "COLLAGE_PROGRESS"  # "off": draw no bars in this process (a stage's helper process)
INTERVAL_S = 0.5  # the most often one bar reports while it runs

T = TypeVar("T")


@dataclass(frozen=True)
class Report:
    """One bar's state: `done` of `total` (None: unknown) `unit`s, its description, the
    rate in units per second since it started and the seconds since then."""

    desc: str
    done: float
    total: float | None
    unit: str = "it"
    rate: float = 0.0
    elapsed: float = 0.0
    postfix: str = ""

    def text(self) -> str:
        done = f"{self.done:g}" + (f"/{self.total:g}" if self.total else "")
        pct = f" {100 * self.done / self.total:3.0f}%" if self.total else ""
        rate = f", {_rate(self.rate, self.unit)}" if self.rate > 0 else ""
        post = f", {self.postfix}" if self.postfix else ""
        return f"{self.desc + ': ' if self.desc else ''}{done} {self.unit}{pct}{rate}{post}"


def _rate(rate: float, unit: str) -> str:
    return f"{rate:.3g} {unit}/s" if rate >= 1 else f"{1 / rate:.3g} s/{unit}"


Sink = Callable[[Report], None]
_sink: Sink | None = None


@contextlib.contextmanager
def reporting(sink: Sink) -> Iterator[None]:
    """While the block runs, every bar in this process reports to `sink` instead of drawing
    (and processes started meanwhile draw none)."""
    global _sink
    old, old_env = _sink, os.environ.get(ENV)
    _sink = sink
    os.environ[ENV] = "off"
    try:
        yield
    finally:
        _sink = old
        if old_env is None:
            os.environ.pop(ENV, None)
        else:
            os.environ[ENV] = old_env


def report(done: float, total: float | None, unit: str = "it", desc: str = "") -> None:
    """A one-off report from a loop without a bar (nothing happens outside a stage)."""
    if _sink is not None:
        _sink(Report(desc, done, total, unit))


@contextlib.contextmanager
def silenced(on: bool = True) -> Iterator[None]:
    """While it holds, no bar is drawn in this process or the processes it starts (a
    command's -q/--quiet); the environment is restored after."""
    if not on:
        yield
        return
    old = os.environ.get(ENV)
    os.environ[ENV] = "off"
    try:
        yield
    finally:
        if old is None:
            os.environ.pop(ENV, None)
        else:
            os.environ[ENV] = old


def bar(
    total: float | None = None,
    *,
    desc: str = "",
    unit: str = "it",
    initial: float = 0,
    disable: bool | None = None,
    **tqdm_kwargs: Any,
) -> Any:
    """A tqdm bar, or inside a stage one that reports to the driver. `disable=True` (the
    caller asked for quiet) is honoured in both; None lets tqdm decide by the terminal."""
    if _sink is not None:
        return _ReportingBar(_sink, total, desc, unit, initial, disabled=disable is True)
    if os.environ.get(ENV) == "off":
        disable = True
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, unit=unit, initial=initial, disable=disable, **tqdm_kwargs)


def track(
    iterable: Iterable[T],
    *,
    total: float | None = None,
    desc: str = "",
    unit: str = "it",
    disable: bool | None = None,
    **tqdm_kwargs: Any,
) -> Iterator[T]:
    """`for x in track(items, desc=...)`: the iterable, counted by a `bar`."""
    if total is None and hasattr(iterable, "__len__"):
        total = len(iterable)  # type: ignore[arg-type]
    with bar(total, desc=desc, unit=unit, disable=disable, **tqdm_kwargs) as b:
        for item in iterable:
            yield item
            b.update(1)


class _ReportingBar:
    """The part of tqdm's interface the project's loops use, reporting to a sink."""

    def __init__(
        self,
        sink: Sink,
        total: float | None,
        desc: str,
        unit: str,
        initial: float,
        *,
        disabled: bool = False,
    ) -> None:
        self._sink, self.total, self.desc, self.unit = sink, total, desc, unit
        self.n = self._start = initial
        self.disable = disabled
        self._t0 = time.perf_counter()
        self._sent = 0.0  # when this bar last reported
        self._postfix = ""
        self._lock = threading.Lock()  # loops may count from helper threads
        self._send(force=True)

    def _send(self, force: bool = False) -> None:
        if self.disable:
            return
        now = time.perf_counter()
        with self._lock:
            if not force and now - self._sent < INTERVAL_S:
                return
            self._sent = now
            elapsed = now - self._t0
            rate = (self.n - self._start) / elapsed if elapsed > 0 else 0.0
            rep = Report(self.desc, self.n, self.total, self.unit, rate, elapsed, self._postfix)
        self._sink(rep)

    def update(self, n: float = 1) -> None:
        self.n += n
        self._send(force=self.total is not None and self.n >= self.total)

    def set_description(self, desc: str = "", refresh: bool = True) -> None:
        self.desc = desc

    def set_postfix(self, ordered_dict: Any = None, refresh: bool = True, **kwargs: Any) -> None:
        items = {**(dict(ordered_dict) if ordered_dict else {}), **kwargs}
        self._postfix = ", ".join(f"{k}={v}" for k, v in items.items())

    def set_postfix_str(self, s: str = "", refresh: bool = True) -> None:
        self._postfix = s

    def reset(self, total: float | None = None) -> None:
        self.n = self._start = 0
        self.total = total
        self._t0 = time.perf_counter()

    def refresh(self) -> None:
        self._send(force=True)

    def write(self, s: str) -> None:
        import logging

        logging.getLogger("collage.progress").info("%s", s)

    def close(self) -> None:
        self._send(force=True)

    def __enter__(self) -> _ReportingBar:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
