"""A run's products at names: `policies/<task>/<method>-seed<k>/` and `outputs.json`.

The stage store names everything by content (`<cache>/train/<32 hex>/`), which is what
makes a run resumable, and no help to someone looking for the policy to deploy. After a
run the runner writes, in the run folder:

  policies/<task>/<method>-seed<k>/   each final policy: a checkpoint folder
                                      (model.safetensors + policy.json) whose files are
                                      hard links to the train stage's (no bytes copied;
                                      they survive `cache` clean-ups and a moved cache),
                                      or copies where the cache is on another file system
  outputs.json                        per task, method and seed: that checkpoint, the
                                      stage folders of the target data, the retrieved sets
                                      the method draws from (retrieved.hdf5, matches) and
                                      its weights, the rollout and offline scores

`collage.policy.rollout.load_policy(RUN_DIR, task=, method=, seed=)`, `collage serve` and
`collage export` read `outputs.json` (its schema: collage.policy.catalog); nobody needs
to search the cache.
"""

from __future__ import annotations

import logging
import os
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from collage.atomic import atomic_dir
from collage.experiment import stages
from collage.experiment.planner import Plan
from collage.experiment.results import RunResults
from collage.experiment.store import StageOutput
from collage.policy.catalog import PolicyOutput, RunOutputs, SetOutput, policy_dir

log = logging.getLogger(__name__)


def publish(
    plan: Plan, outputs: Mapping[str, StageOutput], results: RunResults, run_dir: Path
) -> RunOutputs:
    """Link every finished final policy under `policies/` and write `outputs.json`."""
    from collage.policy.checkpoint import SPEC_FILE, WEIGHTS_FILE, is_checkpoint

    found = RunOutputs(results.name)
    for (task, method, seed), node in plan.train.items():
        out = outputs.get(node.key)
        if out is None or not is_checkpoint(out.path / stages.POLICY_DIR):
            continue
        rel = policy_dir(task, method, seed)
        link = _place(out.path / stages.POLICY_DIR, run_dir / rel, (WEIGHTS_FILE, SPEC_FILE))
        found.policies.append(
            _describe(plan, outputs, results, task, method, seed, node, out, rel, link, run_dir)
        )
    found.save(run_dir)
    return found


def _describe(
    plan: Plan,
    outputs: Mapping[str, StageOutput],
    results: RunResults,
    task: str,
    method: str,
    seed: int,
    node: Any,
    out: StageOutput,
    rel: str,
    link: str,
    run_dir: Path,
) -> PolicyOutput:
    from collage.experiment.stats import OFFLINE_METRICS, wilson_interval

    inputs = dict(node.inputs)
    run = run_dir.resolve()

    def named(path: Path) -> str:
        # relative to the run folder where the cache is inside it (the folder can move)
        p = path.resolve()
        return str(p.relative_to(run)) if p.is_relative_to(run) else str(p)

    def folder(name: str) -> Path | None:
        dep = inputs.get(name)
        done = outputs.get(dep.key) if dep is not None else None
        return done.path if done is not None else None

    sets = []
    for name, dep in node.inputs:
        if name.startswith("set:") and dep.key in outputs:
            p = outputs[dep.key].path
            prior = dict(dep.inputs).get("prior")
            done = outputs.get(prior.key) if prior is not None else None
            sets.append(
                SetOutput(
                    name[4:],
                    named(p),
                    named(p / stages.RETRIEVED),
                    named(p / stages.MATCHES),
                    named(done.path) if done is not None else "",
                )
            )
    weights = None
    if (w := folder("weights")) is not None:
        weights = {k: float(v) for k, v in stages.read_json(w / stages.WEIGHTS)["weights"].items()}
    rollouts = None
    evals = [e for e in results.evaluations if (e.task, e.method, e.seed) == (task, method, seed)]
    if evals:
        e = evals[0]
        wins = round(e.success_rate * e.episodes)
        lo, hi = wilson_interval(wins, e.episodes) if e.episodes else (0.0, 0.0)
        rollouts = {"success_rate": e.success_rate, "episodes": e.episodes, "interval_95": [lo, hi]}
    offline = None
    folds = [r for r in results.offline if (r.task, r.method, r.seed) == (task, method, seed)]
    if folds:
        offline = {"folds": len(folds)}
        for metric in OFFLINE_METRICS:
            offline[metric] = sum(getattr(r, metric) for r in folds) / len(folds)
    target, prior = folder("target"), folder("prior")
    return PolicyOutput(
        task=task,
        method=method,
        seed=seed,
        mixing=node.stage.mixing,
        checkpoint=rel,
        link=link,
        stage=named(out.path),
        target=named(target) if target else "",
        sets=tuple(sets),
        prior=named(prior) if prior else None,
        weights=weights,
        rollouts=rollouts,
        offline=offline,
    )


def _place(src: Path, dst: Path, files: tuple[str, ...]) -> str:
    """`dst` as a folder of hard links to `src`'s files (copies across file systems),
    built aside and renamed into place. An existing `dst` with other bytes is replaced
    (it is this tool's product, the previous policy stays in the cache) with a note."""
    if dst.is_dir():
        if all(_linked(src / f, dst / f) for f in files):
            return "hardlink"
        if all(_same_bytes(src / f, dst / f) for f in files):
            return "copy"
    if dst.exists():
        log.warning(
            "%s: replaced by this run's policy (the previous one is still in the cache)", dst
        )
    how = "hardlink"
    dst.parent.mkdir(parents=True, exist_ok=True)
    with atomic_dir(dst, overwrite=True) as tmp:
        for f in files:
            try:
                os.link(src / f, tmp / f)
            except OSError:  # another file system, or links not allowed: copy the bytes
                shutil.copy2(src / f, tmp / f)
                how = "copy"
    return how


def _linked(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def _same_bytes(a: Path, b: Path) -> bool:
    import filecmp

    try:
        return filecmp.cmp(a, b, shallow=False)
    except OSError:
        return False
