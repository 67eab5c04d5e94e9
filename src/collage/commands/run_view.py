"""What `collage run` shows while stages run: one line per running stage.

On a terminal the lines of the running stages sit below the log of finished ones and are
redrawn in place (each holds its stage's latest progress: count, total, rate). Off a
terminal (a log file, CI) nothing is redrawn: stage starts and ends are plain lines, and
each running stage's progress is a plain line at most every `interval` seconds. Log
records written while the lines are drawn go above them, so the lines stay whole.
"""

from __future__ import annotations

import contextlib
import logging
import shutil
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, TextIO

from collage.progress import Report

TICK_S = 1.0  # a terminal's lines are redrawn this often (elapsed times move)
PLAIN_INTERVAL_S = 30.0  # off a terminal: one progress line per stage at most this often


@dataclass
class _Running:
    label: str
    since: float
    report: Report | None = None
    printed: float = 0.0  # off a terminal: when its last progress line was written


class RunView:
    """Renders executor events (see `Event`) to `stream`; `quiet` shows only failures."""

    def __init__(
        self,
        stream: TextIO,
        *,
        tty: bool | None = None,
        quiet: bool = False,
        interval: float = PLAIN_INTERVAL_S,
    ) -> None:
        self.stream = stream
        self.tty = stream.isatty() if tty is None else tty
        self.quiet = quiet
        self.interval = interval
        self.t0 = time.perf_counter()
        self._running: dict[str, _Running] = {}
        self._drawn = 0  # lines of the running block now on the terminal
        self._lock = threading.RLock()  # the ticker thread draws too

    # -- events -----------------------------------------------------------------------------

    def __call__(self, e: Any) -> None:
        with self._lock:
            if e.status == "progress":
                run = self._running.get(e.node.key)
                if run is not None:
                    run.report = e.progress
                    self._plain_progress(time.perf_counter()) if not self.tty else self._draw()
                return
            if e.status == "log":  # at the level the user asked for, even when quiet
                self.above(e.message)
                return
            if e.status == "start":
                self._running[e.node.key] = _Running(
                    f"{e.node.kind} {e.node.label.text()}", time.perf_counter()
                )
            else:
                self._running.pop(e.node.key, None)
            if not self.quiet or e.status in ("failed", "retry"):
                self.above(self._event_line(e))
            elif self.tty:
                self._draw()

    def _event_line(self, e: Any) -> str:
        if e.status == "start":
            state = "started"
        elif e.status == "cached":
            state = "cached"
        elif e.status == "done":
            state = f"done in {e.seconds:.1f} s"
        else:
            state = f"{e.status} after {e.seconds:.1f} s: {e.message}"
        line = (
            f"[{self._clock()}] [{e.done:>3}/{e.total}] "
            f"{e.node.kind:<9} {e.node.label.text()}  {state}"
        )
        if not self.tty and e.status not in ("cached", "progress"):
            # Off a terminal no block shows what else runs: say it on the line.
            others = [n for n in e.running if n.key != e.node.key]
            if others:
                line += "  · running: " + "; ".join(f"{n.kind} {n.label.text()}" for n in others)
        return line

    def _clock(self) -> str:
        return f"{time.perf_counter() - self.t0:7.1f} s"

    # -- output -----------------------------------------------------------------------------

    def above(self, text: str) -> None:
        """Write `text` (whole lines) above the running block, then redraw the block."""
        with self._lock:
            self._clear()
            self.stream.write(text if text.endswith("\n") else text + "\n")
            self._draw()

    def _clear(self) -> None:
        if self.tty and self._drawn:
            # To the start of the block's first line, then erase to the end of the screen.
            self.stream.write(f"\x1b[{self._drawn}F\x1b[J")
            self._drawn = 0

    def _draw(self) -> None:
        if not self.tty or self.quiet:
            self.stream.flush()
            return
        self._clear()
        width = max(20, shutil.get_terminal_size((100, 24)).columns - 1)
        now = time.perf_counter()
        lines = [self._status(run, now)[:width] for run in self._running.values()]
        for line in lines:  # cut to the width: a wrapped line would break the redraw
            self.stream.write(line + "\n")
        self._drawn = len(lines)
        self.stream.flush()

    def _status(self, run: _Running, now: float) -> str:
        return f"  ▸ {run.label}  {self._what(run, now)}"

    @staticmethod
    def _what(run: _Running, now: float) -> str:
        what = run.report.text() if run.report is not None else "running"
        return f"{what}  ({now - run.since:.0f} s)"

    def _plain_progress(self, now: float) -> None:
        """Off a terminal: a line for each running stage not reported for `interval`."""
        if self.quiet:
            return
        for run in self._running.values():
            if now - max(run.printed, run.since) >= self.interval:
                run.printed = now
                self.stream.write(f"[{self._clock()}] {run.label}  {self._what(run, now)}\n")
        self.stream.flush()

    def tick(self) -> None:
        with self._lock:
            if self.tty:
                self._draw()
            else:
                self._plain_progress(time.perf_counter())

    def finish(self) -> None:
        with self._lock:
            self._clear()
            self._running.clear()
            self.stream.flush()

    # -- while a run lasts ------------------------------------------------------------------

    @contextlib.contextmanager
    def active(self) -> Iterator[RunView]:
        """Tick while the block runs, and route log records on this stream above the lines."""
        stop = threading.Event()

        def ticker() -> None:
            while not stop.wait(TICK_S):
                self.tick()

        thread = threading.Thread(target=ticker, name="run-view", daemon=True)
        handlers = [
            h
            for h in logging.getLogger().handlers
            if isinstance(h, logging.StreamHandler) and h.stream is self.stream
        ]
        shim = _Above(self)
        for h in handlers:
            h.setStream(shim)  # type: ignore[arg-type]
        thread.start()
        try:
            yield self
        finally:
            stop.set()
            thread.join()
            self.finish()
            for h in handlers:
                h.setStream(self.stream)


class _Above:
    """A stream for log handlers: each write goes above the running block."""

    def __init__(self, view: RunView) -> None:
        self.view = view
        self._pending = ""

    def write(self, text: str) -> int:
        self._pending += text
        if "\n" in self._pending:
            whole, self._pending = self._pending.rsplit("\n", 1)
            self.view.above(whole + "\n")
        return len(text)

    def flush(self) -> None:
        if self._pending:
            self.view.above(self._pending)
            self._pending = ""
