"""What a run's finished stages say, as `RunResults`: the evaluations, curves, offline
scores, weights, retrieved sets' make-up and precision, previews and stage times."""

from __future__ import annotations

import importlib.metadata
import platform
import re
import shutil
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

from collage.data.episode import Dataset
from collage.experiment import stages
from collage.experiment.context import RunContext, RunPart
from collage.experiment.graph import Node
from collage.experiment.planner import Plan
from collage.experiment.precision import PriorLabels, SetPrecision, relevant_tasks, set_precision
from collage.experiment.results import (
    PREVIEW_DIR,
    Composition,
    EvalRecord,
    OfflineRecord,
    RunResults,
    StageTime,
    TaskWeights,
)
from collage.experiment.stages.common import dataset_parts
from collage.experiment.store import StageOutput

PACKAGES = (
    "collage",
    "numpy",
    "torch",
    "h5py",
    "pyarrow",
    "numba",
    "opencv-python-headless",
    "sentence-transformers",
    "metaworld",
    "mujoco",
    "matplotlib",
    "pydantic",
    "ray",
)


def package_versions() -> dict[str, str]:
    out = {"python": platform.python_version(), "platform": platform.platform()}
    for name in PACKAGES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def part_name(part: Mapping[str, str]) -> str:
    """A prior part's name: the reader's (an RLDS builder's), else its file or folder name,
    with its parent's where that alone says little (a TFDS version folder "1.0.0", a stage
    folder named by its key)."""
    if part.get("name"):
        return part["name"]
    path = Path(part["path"])
    if re.fullmatch(r"[\d.]+|[0-9a-f]{16,}", path.name):
        return f"{path.parent.name}/{path.name[:12]}"
    return path.name or part["path"]


def matches_by_dataset(
    keys: Iterable[str], parts: Sequence[Mapping[str, str]]
) -> tuple[dict[str, int], dict[str, str]]:
    """(matches per dataset, each dataset's embodiment) of matches by their episode keys;
    `parts`: the prior's datasets (stages.common.dataset_parts), a key's "i:" prefix names
    its part where there are several (each named by `part_name`)."""
    plain = [part_name(p) if len(parts) > 1 else p["path"] for p in parts]
    # two folders of one name stay two datasets
    names = [f"{n} #{i}" if plain.count(n) > 1 else n for i, n in enumerate(plain)]
    counts = dict.fromkeys(names, 0)
    for key in keys:
        i = next((i for i, p in enumerate(parts) if p["prefix"] and key.startswith(p["prefix"])), 0)
        counts[names[i]] += 1
    robots = {n: str(p.get("embodiment") or "") for n, p in zip(names, parts, strict=True)}
    return {n: c for n, c in counts.items() if c}, robots


class Collector(RunPart):
    """Reads finished stages into RunResults; what it reads beyond the stages' summaries
    (the prior's labels, each target's own task, each set's precision) once per run."""

    def __init__(self, ctx: RunContext, run_dir: Path) -> None:
        super().__init__(ctx)
        self.run_dir = run_dir
        self._labels: dict[str, PriorLabels] = {}
        self._own_tasks: dict[str, str] = {}
        self._precision: dict[tuple[str, tuple[str, ...]], SetPrecision] = {}
        self._datasets: dict[str, Dataset] = {}  # data stage key -> its dataset, opened once
        self._action_dims: dict[str, int] = {}
        self._sources: dict[str, tuple[dict[str, int], dict[str, str], str]] = {}

    def collect(
        self, plan: Plan, outputs: Mapping[str, StageOutput], started: str = "", finished: str = ""
    ) -> RunResults:
        """RunResults from the finished stages, in graph order (the same whatever order
        the executor finished them in)."""
        cfg = self.cfg
        res = RunResults(
            name=cfg.run.name,
            config_text=cfg.text,
            config=cfg.to_dict(),
            versions=package_versions(),
            tasks=list(cfg.target_tasks),
            methods=list(cfg.run.methods),
            seeds=list(cfg.run.seeds),
            started=started,
            finished=finished,
        )
        mw = cfg.data.metaworld
        if mw is not None and mw.control_demos:
            res.notes.append(
                f"Positive control: the prior also holds {mw.control_demos} demonstrations of "
                f"each target task itself (generated from seed {mw.resolved_control_seed}; "
                f"D_target from seed {mw.seed}), so retrieval can find the target's own task."
            )
        read = stages.read_json
        for (task, name), node in plan.retrieve.items():
            if node.key in outputs:
                s = read(outputs[node.key].file(stages.SUMMARY))
                by_dataset, robots, target_robot = self._by_dataset(node, outputs)
                res.compositions.append(
                    Composition(
                        task,
                        name,
                        s["by_task"],
                        int(s["frames"]),
                        tuple(s.get("notes", ())),
                        by_dataset,
                        robots,
                        target_robot,
                    )
                )
        res.precision = self._set_precisions(plan, outputs)
        for (task, method), node in plan.weigh.items():
            if node.key in outputs:
                doc = read(outputs[node.key].file(stages.WEIGHTS))
                scale = str(doc.get("score_scale", "sum"))
                width = int(doc.get("action_dim", 0)) or self._action_dim(node, outputs)
                scores = doc.get("scores", {})
                if scale == "per-dimension":  # the scores the softmax read
                    scores = {m: float(v) / width for m, v in scores.items()}
                res.weights.append(
                    TaskWeights(
                        task,
                        cfg.weighting.seed,
                        doc["weights"],
                        scores,
                        method,
                        float(doc.get("temperature", 0.0)),
                        str(doc.get("reduction", "")),
                        width,
                        scale,
                    )
                )
        for (task, method, seed), node in plan.evaluate.items():
            if node.key in outputs:
                doc = read(outputs[node.key].file(stages.EVAL))
                res.evaluations.append(
                    EvalRecord.from_eval(task, method, seed, doc, cfg.policy.train.steps)
                )
        for (task, method, seed, step), node in plan.curve.items():
            if node.key in outputs:
                doc = read(outputs[node.key].file(stages.EVAL))
                res.curve.append(EvalRecord.from_eval(task, method, seed, doc, step))
        for (task, method, seed, fold), node in plan.offline.items():
            if node.key in outputs:
                doc = read(outputs[node.key].file(stages.OFFLINE))
                res.offline.append(OfflineRecord(task, method, seed, fold, **doc))
        for task, node in plan.preview.items():
            out = outputs.get(node.key)
            if out is not None and out.file(stages.PREVIEW).is_file():
                dst = self.run_dir / PREVIEW_DIR / f"{task}.npz"
                dst.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(out.file(stages.PREVIEW), dst)
                res.previews[task] = f"{PREVIEW_DIR}/{task}.npz"
        for node in plan.graph:
            out = outputs.get(node.key)
            if out is not None:
                lab = node.label
                res.stage_times.append(
                    StageTime(
                        node.kind,
                        out.seconds,
                        out.cached,
                        node.key,
                        lab.task,
                        lab.method,
                        lab.seed,
                        lab.detail,
                        out.cpu_seconds,
                    )
                )
        return res

    def _data(self, node: Node, outputs: Mapping[str, StageOutput]) -> Dataset | None:
        if node.key not in self._datasets and node.key in outputs:
            self._datasets[node.key] = stages.open_data(outputs[node.key].path)
        return self._datasets.get(node.key)

    def _by_dataset(
        self, node: Node, outputs: Mapping[str, StageOutput]
    ) -> tuple[dict[str, int], dict[str, str], str]:
        """A retrieved set's matches per prior dataset (an episode key's "i:" prefix names
        the part of a prior of several paths), each dataset's embodiment and the target's:
        computed here, from the matches, so the retrieve stage (and its key) stays as it is."""
        from collage.retrieval import read_matches

        if node.key in self._sources:  # collect() runs after every stage: read once
            return self._sources[node.key]
        prior = self._data(node.input("prior"), outputs)
        target = self._data(node.input("segments").input("target"), outputs)
        if prior is None:
            return {}, {}, ""
        matches = read_matches(outputs[node.key].file(stages.MATCHES))
        counts, robots = matches_by_dataset((m.episode_key for m in matches), dataset_parts(prior))
        target_robot = str(dataset_parts(target)[0]["embodiment"] or "") if target else ""
        got = self._sources[node.key] = (counts, robots, target_robot)
        return got

    def _action_dim(self, weigh: Node, outputs: Mapping[str, StageOutput]) -> int:
        """The target's action width: the reference scores are log-likelihoods summed over
        it (0 where the target's stage is not in this run's outputs)."""
        refs = [n for name, n in weigh.inputs if name.startswith("ref:")]
        target = refs[0].input("target") if refs else None
        if target is None:
            return 0
        if target.key not in self._action_dims:
            ds = self._data(target, outputs)
            if ds is None or not len(ds):
                return 0
            self._action_dims[target.key] = int(ds[0].actions.shape[1])
        return self._action_dims[target.key]

    def _set_precisions(self, plan: Plan, outputs: Mapping[str, StageOutput]) -> list[SetPrecision]:
        """Each finished retrieved set's precision against the relevant prior tasks
        (`[data].relevant`, else the target's own task where the prior holds it)."""
        from collage.retrieval import read_matches

        data = self.cfg.data.metaworld or self.cfg.data.files
        relevant = data.relevant if data is not None else {}
        out: list[SetPrecision] = []
        for (task, name), node in plan.retrieve.items():
            prior_node = node.input("prior")
            done, prior_out = outputs.get(node.key), outputs.get(prior_node.key)
            if done is None or prior_out is None:
                continue
            if prior_node.key not in self._labels:  # once: it reads every prior episode
                prior = self._data(prior_node, outputs)
                assert prior is not None
                self._labels[prior_node.key] = PriorLabels.of(prior)
            labels = self._labels[prior_node.key]
            chosen = relevant_tasks(
                task, relevant, labels, self._own_task(task, node.input("segments"), outputs)
            )
            if chosen is None:
                continue
            key = (node.key, chosen[0])
            if key not in self._precision:
                matches = read_matches(done.file(stages.MATCHES))
                self._precision[key] = set_precision(task, name, matches, labels, *chosen)
            out.append(self._precision[key])
        return out

    def _own_task(
        self, task: str, segments: Node, outputs: Mapping[str, StageOutput]
    ) -> str | None:
        """The task label of a target's own demonstrations (Meta-World: its name)."""
        if self.cfg.data.metaworld is not None:
            return task
        target = segments.input("target")
        if target.key not in self._own_tasks and (ds := self._data(target, outputs)) is not None:
            self._own_tasks[target.key] = ds[0].task if len(ds) else task
        return self._own_tasks.get(target.key)
