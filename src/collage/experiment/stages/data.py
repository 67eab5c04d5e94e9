"""Data stages: demonstrations generated in Meta-World, or the user's own files."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from collage.errors import UserError
from collage.experiment.graph import Stage, keyed_unless_default, stage
from collage.experiment.stages.common import (
    DatasetSpec,
    open_data,
    spec_seen_from,
    write_dataset,
)


# version 2: files carry the writer's `filled` mark on the rewards and dones the generator
# does not record (collage.data.robomimic_writer.FILLED_ATTR): other bytes, so another key.
@stage("generate", version=2, cost=20.0)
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
    # per path, its config entry's own reader options (selection, cameras, camera_map)
    # over `reader`; () when no entry has any (keyed only when set: plain paths keep
    # their keys)
    readers: tuple[Mapping[str, Any], ...] = keyed_unless_default(())

    def run(self, inputs: Mapping[str, Path], work: Path) -> None:
        write_dataset(
            work,
            DatasetSpec(
                paths=tuple(self.paths),
                name=", ".join(self.paths),
                reader=dict(self.reader),
                first=self.first,
                readers=tuple(dict(r) for r in self.readers),
            ),
        )


@stage("combine", cost=0.5)
class Combine(Stage):
    """One dataset made of the data stages `part:0`, `part:1`, ... (e.g. the prior and the
    positive control's demonstrations of the target tasks), not copied: `dataset.json`
    points at the parts' folders, relative to this one (the store keeps every kind's
    entries side by side, so the path holds wherever the cache is).

    Inputs `target:<task>` are checked against: a part holding a copy of a target
    demonstration (the same actions, bit for bit) would retrieve it for itself, so the
    stage refuses it, naming both.
    """

    name: str

    def run(self, inputs: Mapping[str, Path], work: Path) -> None:
        from collage.data.checks import actions_digest

        parts = sorted((n for n in inputs if n.startswith("part:")), key=lambda n: int(n[5:]))
        wanted = {}
        for name in sorted(n for n in inputs if n.startswith("target:")):
            for ep in open_data(inputs[name]):
                wanted[actions_digest(ep)] = f"{name[7:]} episode {ep.key!r}"
        paths: list[str] = []
        for name in parts:
            folder = inputs[name]
            for ep in open_data(folder):
                if (twin := wanted.get(actions_digest(ep))) is not None:
                    raise UserError(
                        f"{self.name}: episode {ep.key!r} of {name} is a copy of the target "
                        f"demonstration {twin}; it would be retrieved for itself (generate "
                        "it from another seed)"
                    )
            paths += spec_seen_from(folder).paths
        write_dataset(work, DatasetSpec(paths=tuple(paths), name=f"metaworld:{self.name}"))


@stage("fold", cost=0.1)
class Fold(Stage):
    """Fold `fold` of leave-one-out over the target data stage `data`: every episode but
    `fold` (`held_out` False: what the fold trains on) or that episode alone (True: what
    it is scored on). Episode keys stay the target's, so the held-out demonstration is
    the same episode in both. Nothing is copied."""

    fold: int
    held_out: bool

    def run(self, inputs: Mapping[str, Path], work: Path) -> None:
        spec = spec_seen_from(inputs["data"])
        n = len(spec.select) if spec.select else len(open_data(inputs["data"]))
        if not 0 <= self.fold < n or n < 2:
            raise UserError(
                f"{spec.name}: fold {self.fold} of {n} demonstrations (offline "
                "evaluation needs at least 2)"
            )
        order = list(spec.select) if spec.select else list(range(n))
        chosen = (
            [order[self.fold]] if self.held_out else order[: self.fold] + order[self.fold + 1 :]
        )
        write_dataset(work, dataclasses.replace(spec, select=tuple(chosen)))
