"""Where a run's policies are: the schema of `outputs.json` and the lookup in it.

`collage run` writes it (collage.experiment.outputs.publish) with one entry per final
policy (task × method × seed): its checkpoint folder under `policies/`, the stage folders
it came from, its weights and scores. `load_policy(RUN_DIR, task=, method=, seed=)`,
`collage serve` and `collage export` read it here.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from collage.atomic import write_json
from collage.errors import UserError

OUTPUTS_FILE = "outputs.json"
POLICIES_DIR = "policies"
FORMAT = "collage-outputs/1"


@dataclass(frozen=True)
class SetOutput:
    """One retrieved set a policy draws from: its retrieve stage's files."""

    name: str
    stage: str  # the retrieve stage folder
    retrieved: str  # retrieved.hdf5 in it
    matches: str  # matches.parquet in it
    # the prior data stage folder it was retrieved from: a set storing only the cameras
    # its policies read gets the others from there (the export); "" in older files
    prior: str = ""


@dataclass(frozen=True)
class PolicyOutput:
    """One final policy (task × method × seed) and what it came from.

    Folders are relative to the run folder where the cache is inside it, else absolute;
    `RunOutputs.load` makes them absolute (`checkpoint` stays relative)."""

    task: str
    method: str
    seed: int
    mixing: str  # collage.policy.mixing
    checkpoint: str  # relative to the run folder: policies/<task>/<method>-seed<k>
    link: str  # "hardlink" or "copy" (how the checkpoint's files got there)
    stage: str  # the train stage folder
    target: str  # the target data stage folder
    sets: tuple[SetOutput, ...] = ()
    prior: str | None = None  # the prior data stage folder (multi-task mixing)
    weights: Mapping[str, float] | None = None  # weighted mixings: per set (and "target")
    rollouts: Mapping[str, Any] | None = None  # success rate, episodes, 95% Wilson interval
    offline: Mapping[str, Any] | None = None  # means over the folds' held-out scores

    @property
    def label(self) -> str:
        return f"{self.task}/{self.method}-seed{self.seed}"


@dataclass
class RunOutputs:
    """What `outputs.json` holds."""

    run: str
    policies: list[PolicyOutput] = field(default_factory=list)
    format: str = FORMAT

    def matching(
        self, task: str | None = None, method: str | None = None, seed: int | None = None
    ) -> list[PolicyOutput]:
        """The policies with the given fields (None: any)."""
        return [
            p
            for p in self.policies
            if (task is None or p.task == task)
            and (method is None or p.method == method)
            and (seed is None or p.seed == seed)
        ]

    def select(
        self,
        task: str | None = None,
        method: str | None = None,
        seed: int | None = None,
        *,
        where: str = "run",
        any_seed: bool = False,
    ) -> PolicyOutput:
        """The one policy matching the given fields (with `any_seed`, the first seed of the
        one task and method that match); one line listing the choices when none or several
        match."""
        found = self.matching(task, method, seed)
        if any_seed and found and len({(p.task, p.method) for p in found}) == 1:
            return found[0]
        if len(found) == 1:
            return found[0]
        asked = ", ".join(
            f"{k}={v}"
            for k, v in (("task", task), ("method", method), ("seed", seed))
            if v is not None
        )
        choices = ", ".join(p.label for p in self.policies) or "none (no policy finished)"
        if not found:
            raise UserError(f"{where}: no policy for {asked or 'the run'}; it has: {choices}")
        fields = [
            f
            for f, vals in (
                ("task", {p.task for p in found}),
                ("method", {p.method for p in found}),
                ("seed", {p.seed for p in found}),
            )
            if len(vals) > 1
        ]
        raise UserError(
            f"{where}: {len(found)} policies match; choose with "
            f"{', '.join(f'--{f}' for f in fields)} (has: "
            f"{', '.join(p.label for p in found)})"
        )

    def save(self, run_dir: Path) -> Path:
        return write_json(Path(run_dir) / OUTPUTS_FILE, asdict(self), overwrite=True)

    @classmethod
    def load(cls, run_dir: str | os.PathLike[str]) -> RunOutputs:
        path = Path(run_dir) / OUTPUTS_FILE
        if not path.is_file():
            raise UserError(
                f"{run_dir}: no {OUTPUTS_FILE} (not a finished `collage run` "
                "folder, or one from before outputs were recorded: run it again)"
            )
        try:
            raw = json.loads(path.read_text())
            if raw.get("format") != FORMAT:
                raise ValueError(f"format {raw.get('format')!r}, expected {FORMAT!r}")
            root = Path(run_dir).resolve()

            def at(p: str | None) -> str | None:
                return p if not p else str(root / p)  # an absolute p stays as it is

            policies = [
                PolicyOutput(
                    **{
                        **p,
                        "stage": at(p["stage"]),
                        "target": at(p["target"]),
                        "prior": at(p["prior"]),
                        "sets": tuple(
                            SetOutput(
                                s["name"],
                                *(at(s[k]) for k in ("stage", "retrieved", "matches")),
                                at(s.get("prior", "")),
                            )
                            for s in p["sets"]
                        ),
                    }
                )
                for p in raw["policies"]
            ]
            return cls(str(raw["run"]), policies)
        except (json.JSONDecodeError, TypeError, KeyError, ValueError, AttributeError) as err:
            raise UserError(f"{path}: not a valid outputs file ({err})") from None


def policy_dir(task: str, method: str, seed: int) -> str:
    """`policies/<task>/<method>-seed<k>` (a task name is a path part: no separators)."""
    safe = task.replace(os.sep, "_").replace("/", "_")
    safe = "_" if safe in ("", ".", "..") else safe
    return f"{POLICIES_DIR}/{safe}/{method}-seed{seed}"


def resolve_policy(
    source: str | os.PathLike[str],
    *,
    task: str | None = None,
    method: str | None = None,
    seed: int | None = None,
) -> Path:
    """The checkpoint folder `source` names: an experiment run folder (with `outputs.json`;
    `task`, `method`, `seed` choose among its policies), a `policies/...` folder, a
    `collage train --out` folder, a train stage folder, or a checkpoint file."""
    from collage.policy.checkpoint import checkpoint_folder, is_checkpoint

    p = Path(source)
    chosen = {
        k: v for k, v in (("task", task), ("method", method), ("seed", seed)) if v is not None
    }
    if p.is_dir() and (p / OUTPUTS_FILE).is_file():
        entry = RunOutputs.load(p).select(task, method, seed, where=str(p))
        folder = (p / entry.checkpoint).resolve()
        if not folder.is_relative_to(p.resolve()):
            raise UserError(
                f"{p / OUTPUTS_FILE}: checkpoint {entry.checkpoint!r} lies outside the run folder"
            )
        return checkpoint_folder(folder)
    if chosen:
        raise UserError(
            f"{source}: not an experiment run folder (no {OUTPUTS_FILE}), so "
            f"{', '.join(f'--{k}' for k in chosen)} cannot choose a policy in it "
            "(they choose among a run folder's policies)"
        )
    if p.is_dir() and not is_checkpoint(p) and is_checkpoint(p / "policy"):
        return p / "policy"  # a train stage folder of the cache
    return checkpoint_folder(p)
