"""`collage run`: an experiment config becomes a stage graph; an executor runs it.

The runner holds no algorithm and runs nothing itself; each concern has its module:
`validate()` checks everything checkable before the first stage
(collage.experiment.checks), `plan()` builds the graph (collage.experiment.planner; the
stage kinds are in collage.experiment.stages), the executor (`[run].executor`: inline,
local or ray; collage.experiment.executors) runs whatever is ready, and `collect()` reads
the finished stages into `RunResults` for the report (collage.experiment.collect). What
they share is a `RunContext` (collage.experiment.context).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from collage.atomic import atomic_file
from collage.experiment.cache_place import cache_root
from collage.experiment.checks import DataChecks
from collage.experiment.collect import Collector
from collage.experiment.config import ExperimentConfig
from collage.experiment.context import RunContext
from collage.experiment.executors import Event, make_backend, run_graph
from collage.experiment.graph import Resources
from collage.experiment.outputs import publish
from collage.experiment.planner import Plan, Planner
from collage.experiment.results import PolicyRef, RunResults
from collage.experiment.store import StageOutput, StageStore
from collage.policy.catalog import RunOutputs


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


class Runner:
    """Runs one experiment config into `run_dir` (results.json, previews/, report/,
    policies/ and outputs.json: collage.experiment.outputs): the
    checks (collage.experiment.checks), the graph (planner), an executor, the results
    (collect)."""

    def __init__(
        self,
        config: ExperimentConfig,
        run_dir: str | Path,
        *,
        progress: Callable[[Event], None] | None = None,
    ) -> None:
        self.run_dir = Path(run_dir)
        # [run].cache (relative to the config file), else the user's cache (cache_place)
        self.store = StageStore(cache_root(config, self.run_dir))
        self.ctx = RunContext(config)
        self.methods = self.ctx.methods
        self.sets = self.ctx.sets
        self._progress = progress or (lambda e: None)
        self._checks = DataChecks(self.ctx, self.run_dir, self.store.root)
        self._planner = Planner(self.ctx)
        self._collector = Collector(self.ctx, self.run_dir)
        self.published: RunOutputs | None = None  # policies/ and outputs.json, after run()

    @property
    def cfg(self) -> ExperimentConfig:
        """The config, with the defaults `validate()` fitted to the data."""
        return self.ctx.cfg

    @property
    def notes(self) -> list[str]:
        """What the run chose for the user (collage.experiment.fitted), one line each."""
        return self.ctx.notes

    def modalities(self) -> list[str]:
        """Every modality some method's data comes from, in registry order."""
        return self.ctx.modalities()

    def validate(self) -> None:
        """Everything checkable before the first stage (collage.experiment.checks)."""
        self._checks.validate()

    def plan(self) -> Plan:
        """The stage graph of the whole run (no work; user files are fingerprinted)."""
        return self._planner.plan()

    def collect(
        self, plan: Plan, outputs: Mapping[str, StageOutput], started: str = "", finished: str = ""
    ) -> RunResults:
        """RunResults from the finished stages (collage.experiment.collect)."""
        return self._collector.collect(plan, outputs, started, finished)

    def run(self, plan: Plan | None = None) -> RunResults:
        """Run (or resume) every stage; write results.json; return the results."""
        cfg = self.cfg
        plan = plan or self.plan()
        self.run_dir.mkdir(parents=True, exist_ok=True)
        with atomic_file(self.run_dir / "config.toml", overwrite=True) as tmp:
            tmp.write_text(cfg.text)
        started = _now()
        outputs: dict[str, StageOutput] = {}
        evaluations = {
            n.key for n in (*plan.evaluate.values(), *plan.curve.values(), *plan.offline.values())
        }

        def on_event(e: Event) -> None:
            self._progress(e)
            if e.output is not None:
                outputs[e.node.key] = e.output
                if e.node.key in evaluations:  # a partial report is possible at any time
                    self.collect(plan, outputs, started).save(self.run_dir)

        backend = make_backend(
            cfg.run.executor,
            cpus=cfg.run.cpus,
            memory_gb=cfg.run.memory_gb,
            ray_address=cfg.run.ray_address,
            retries=cfg.run.retries,
        )
        outputs = run_graph(
            plan.graph, self.store, backend, on_event=on_event, retries=cfg.run.retries
        )
        results = self.collect(plan, outputs, started, finished=_now())
        self.published = publish(plan, outputs, results, self.run_dir)
        results.policies = [
            PolicyRef(p.task, p.method, p.seed, p.checkpoint, p.link)
            for p in self.published.policies
        ]
        results.save(self.run_dir)
        return results

    def dry_run(self, plan: Plan | None = None) -> list[DryRunRow]:
        """Every stage of the graph: its key, whether the cache has it, its resources."""
        plan = plan or self.plan()
        return [
            DryRunRow(
                n.kind,
                n.label.text(),
                n.key,
                self.store.lookup(n.kind, n.key) is not None,
                n.resources,
                [dep.key for _, dep in n.inputs],
            )
            for n in plan.graph
        ]


@dataclass(frozen=True)
class DryRunRow:
    kind: str
    label: str
    key: str
    cached: bool
    resources: Resources
    inputs: Sequence[str]
