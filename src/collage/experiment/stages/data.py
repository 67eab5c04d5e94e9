"""Data stages: demonstrations generated in Meta-World, or the user's own files."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from collage.experiment.graph import Stage, stage
from collage.experiment.stages.common import DatasetSpec, write_dataset


@stage("generate", cost=20.0)
class GenerateMetaWorld(Stage):
    """Scripted-expert demonstrations, one HDF5 file per task, in the stage folder.

    The generator skips task files an interrupted attempt already finished; `workers`
    simulator processes run the episodes (the stage's threads count them).
    """

    tasks: tuple[str, ...]
    demos: int
    image_size: int
    camera: str
    seed: int
    workers: int
    name: str  # how matches and errors refer to the dataset ("prior" or the task)

    def run(self, inputs: Mapping[str, Path], work: Path) -> None:
        from collage.envs.metaworld import GenerateConfig, generate_demos

        kwargs: dict[str, Any] = {"camera": self.camera} if self.camera else {}
        generate_demos(
            GenerateConfig(
                out=work,
                tasks=tuple(self.tasks),
                demos=self.demos,
                image_size=self.image_size,
                seed=self.seed,
                workers=self.workers,
                **kwargs,
            )
        )
        write_dataset(work, DatasetSpec(paths=(".",), name=f"metaworld:{self.name}"))


@stage("data", cost=0.1)
class UserFiles(Stage):
    """The user's files, not copied: the folder only says how to open them.

    `fingerprint` is the content fingerprint of what is read, so a changed file gets a
    new key (and so does everything computed from it).
    """

    paths: tuple[str, ...]  # absolute
    reader: Mapping[str, Any]
    first: int  # only the first `first` episodes of each path (0: all)
    fingerprint: str

    def run(self, inputs: Mapping[str, Path], work: Path) -> None:
        write_dataset(
            work,
            DatasetSpec(paths=tuple(self.paths), name=", ".join(self.paths),
                        reader=dict(self.reader), first=self.first),
        )
