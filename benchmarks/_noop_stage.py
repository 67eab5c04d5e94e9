"""An empty stage kind for benchmarks/bench_scheduler.py (importable by pool and Ray
workers, which is why it is a module of its own)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from collage.experiment.graph import Stage, stage


@stage("bench-noop")
class Noop(Stage):
    """Writes one small file: what it costs is the executor's overhead."""

    index: int

    def run(self, inputs: Mapping[str, Path], work: Path) -> None:
        (work / "i.txt").write_text(str(self.index))
