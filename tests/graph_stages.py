"""Small stage kinds for the executor and store tests (importable by pool workers).

Each writes what it did into its folder so tests can check results, resumption and
packing without timing anything.
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Mapping
from pathlib import Path

from collage.errors import UserError
from collage.experiment.graph import Stage, stage


def _total(inputs: Mapping[str, Path], value: int) -> int:
    return value + sum(int((p / "n.txt").read_text()) for p in inputs.values())


@stage("test-add")
class Add(Stage):
    """n = value + the inputs' n. While running it holds a marker in `board` (threads
    inside), and it fails if the markers there add up to more than `cpus` threads; with
    `wait_for`, it waits until a stage of that value has started (proof of overlap)."""

    value: int
    board: str = ""
    cpus: int = 0
    threads: int = 1
    wait_for: int = -1

    def run(self, inputs: Mapping[str, Path], work: Path) -> None:
        board = Path(self.board) if self.board else None
        if board is not None:
            board.mkdir(parents=True, exist_ok=True)
            (board / f"started-{self.value}").write_text(str(os.getpid()))
            marker = board / f"running-{self.value}"
            marker.write_text(str(self.threads))
            busy = sum(int(p.read_text()) for p in board.glob("running-*"))
            if self.cpus and busy > self.cpus:
                raise RuntimeError(f"{busy} threads running on {self.cpus} cpus")
            deadline = time.monotonic() + 120
            while self.wait_for >= 0 and not (board / f"started-{self.wait_for}").exists():
                if time.monotonic() > deadline:
                    raise RuntimeError(f"stage {self.wait_for} never ran beside {self.value}")
                time.sleep(0.05)
            time.sleep(0.2)
            marker.unlink()
        (work / "n.txt").write_text(str(_total(inputs, self.value)))
        (work / "pid.txt").write_text(str(os.getpid()))


@stage("test-parts")
class Parts(Stage):
    """Writes `parts` files one by one (`delay` s apart), skipping those an interrupted
    attempt already wrote, then n = their sum; every process that worked on it is
    listed in pids.txt."""

    parts: int
    delay: float = 0.0

    def run(self, inputs: Mapping[str, Path], work: Path) -> None:
        with open(work / "pids.txt", "a") as f:
            f.write(f"{os.getpid()}\n")
        for i in range(self.parts):
            part = work / f"part{i}"
            if part.exists():
                continue
            time.sleep(self.delay)
            tmp = work / f".part{i}.tmp"
            tmp.write_text(str(i * i))
            os.replace(tmp, part)
        total = sum(int((work / f"part{i}").read_text()) for i in range(self.parts))
        (work / "n.txt").write_text(str(_total(inputs, total)))


@stage("test-fail")
class Fail(Stage):
    """Raises a UserError (user=True) or a bug."""

    user: bool

    def run(self, inputs: Mapping[str, Path], work: Path) -> None:
        if self.user:
            raise UserError("test-fail: a value the user got wrong")
        raise ValueError("test-fail: a bug")


@stage("test-bar")
class Bar(Stage):
    """A stage with a tqdm bar (which makes a multiprocessing lock in its process) that
    runs for `seconds`; with `fail`, it waits until a bar has started in `board`, then
    raises a UserError (the run fails while the other is mid-stage)."""

    seconds: float
    board: str
    fail: bool = False

    def run(self, inputs: Mapping[str, Path], work: Path) -> None:
        board = Path(self.board)
        if self.fail:
            deadline = time.monotonic() + 120
            while not (board / "bar-started").exists() and time.monotonic() < deadline:
                time.sleep(0.05)
            raise UserError("test-bar: failed while another stage runs")
        from tqdm.auto import tqdm

        with tqdm(total=1, disable=False) as bar:
            (board / "bar-started").write_text(str(os.getpid()))
            time.sleep(self.seconds)
            bar.update(1)
        (work / "n.txt").write_text("1")


@stage("test-progress")
class Counting(Stage):
    """Counts `steps` on a progress bar (`delay` s each) that would draw on stderr outside
    the executor (disable=False), and a tqdm bar in a process it starts; with `board`, it
    first waits until the stage counting to `wait_for` has started (proof of overlap);
    with `warn`, it logs that warning halfway."""

    steps: int
    delay: float = 0.02
    board: str = ""
    wait_for: int = -1
    warn: str = ""  # logged as a warning halfway

    def run(self, inputs: Mapping[str, Path], work: Path) -> None:
        import subprocess
        import sys

        from collage.progress import bar

        if self.board:
            board = Path(self.board)
            board.mkdir(parents=True, exist_ok=True)
            (board / f"started-{self.steps}").write_text("")
            deadline = time.monotonic() + 120
            while not (board / f"started-{self.wait_for}").exists():
                if time.monotonic() > deadline:
                    raise RuntimeError(f"stage {self.wait_for} never ran beside {self.steps}")
                time.sleep(0.02)
        # A helper process's own bar (it inherits COLLAGE_PROGRESS=off).
        subprocess.run(
            [
                sys.executable,
                "-c",
                "from collage.progress import bar\n"
                "with bar(3, desc='helper', disable=False) as b: b.update(3)",
            ],
            check=True,
        )
        with bar(self.steps, desc=f"count to {self.steps}", unit="tick", disable=False) as b:
            for i in range(self.steps):
                time.sleep(self.delay)
                b.update(1)
                if self.warn and i == self.steps // 2:
                    logging.getLogger("graph_stages").warning("%s", self.warn)
        (work / "n.txt").write_text(str(self.steps))


def read_n(folder: Path) -> int:
    return int((folder / "n.txt").read_text())


def record(folder: Path) -> dict:
    return json.loads((folder / "_stage.json").read_text())
