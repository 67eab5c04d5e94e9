"""`collage run`: an experiment config becomes a stage graph; an executor runs it.

The runner holds no algorithm and runs nothing itself: `plan()` builds the graph (one
node per data set, encoder fit, embedding, segmentation, retrieved set, reference policy,
weighting, trained policy, evaluation and preview; collage.experiment.stages), the
executor (`[run].executor`: inline, local or ray; collage.experiment.executors) runs
whatever is ready, and `collect()` reads the finished stages into `RunResults` for the
report. Everything checkable is checked by `validate()` before the first stage runs.
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import logging
import os
import platform
import shutil
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from collage.atomic import atomic_file, check_dir_location
from collage.data.checks import actions_digest
from collage.data.episode import Dataset, Episode
from collage.data.options import reader_options_for
from collage.data.summary import ee_pos_note, missing_text
from collage.errors import UserError
from collage.experiment import stages
from collage.experiment.config import ExperimentConfig, StageResources, resolve_path
from collage.experiment.executors import Event, make_backend, run_graph
from collage.experiment.graph import Graph, Label, Node, Resources
from collage.experiment.methods import FUSE, METHODS, Method, RetrievedSet, retrieved_sets_for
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
from collage.experiment.stages.common import concat_datasets, first_episodes
from collage.experiment.stages.data import Combine, Fold, GenerateMetaWorld, UserFiles
from collage.experiment.stages.evaluate import Evaluate, Score
from collage.experiment.stages.features import Embed, FitEncoder
from collage.experiment.stages.policy import Reference, Train, Weigh
from collage.experiment.stages.preview import MakePreview
from collage.experiment.stages.retrieval import Retrieve, Segment
from collage.experiment.store import StageOutput, StageStore
from collage.modalities import MODALITIES, NEEDS
from collage.retrieval.kinds import RETRIEVAL_KINDS

log = logging.getLogger(__name__)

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


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


@dataclass
class Plan:
    """The stage graph of a run, and the nodes the results are read from."""

    graph: Graph
    retrieve: dict[tuple[str, str], Node] = field(default_factory=dict)  # (task, set)
    weigh: dict[tuple[str, str], Node] = field(default_factory=dict)  # (task, method)
    train: dict[tuple[str, str, int], Node] = field(default_factory=dict)  # task, method, seed
    evaluate: dict[tuple[str, str, int], Node] = field(default_factory=dict)
    # learning curves: (task, method, seed, step) → the rollouts of that snapshot
    curve: dict[tuple[str, str, int, int], Node] = field(default_factory=dict)
    # offline evaluation: (task, method, seed, fold) → the held-out demonstration's score
    offline: dict[tuple[str, str, int, int], Node] = field(default_factory=dict)
    preview: dict[str, Node] = field(default_factory=dict)


class Runner:
    """Runs one experiment config into `run_dir` (results.json, previews/, report/)."""

    def __init__(
        self,
        config: ExperimentConfig,
        run_dir: str | Path,
        *,
        progress: Callable[[Event], None] | None = None,
    ) -> None:
        self.cfg = config
        self.run_dir = Path(run_dir)
        # [run].cache, like every path in a config, is relative to the config file
        cache = (resolve_path(config, config.run.cache) if config.run.cache
                 else self.run_dir / "cache")
        self.store = StageStore(cache.resolve())
        self.methods: list[Method] = [METHODS[m] for m in config.run.methods]
        self.sets: list[RetrievedSet] = retrieved_sets_for(self.methods, config.run.fuse)
        self._progress = progress or (lambda e: None)
        self._opened: dict[str, Dataset] = {}  # user files opened by validate()
        # what collect() reads beyond the stages' summaries, once: the prior's labels and
        # each target's own task, per data stage key; each set's precision
        self._labels: dict[str, PriorLabels] = {}
        self._own_tasks: dict[str, str] = {}
        self._precision: dict[tuple[str, tuple[str, ...]], SetPrecision] = {}
        self._libero: dict[str, LiberoTarget] = {}  # target task -> its LIBERO task

    # -- validation (before any work) -------------------------------------------------

    def modalities(self) -> list[str]:
        """Every modality some method's data comes from, in registry order."""
        used = {m for method in self.methods for m in method.modalities(self.cfg.run.fuse)}
        return [m for m in MODALITIES if m in used]

    def validate(self) -> None:
        """Check what the config alone cannot: task names, the data against what every
        method needs, output locations, the CUDA devices the config names."""
        where = self.cfg.path
        self._check_devices()
        if self.cfg.data.metaworld is not None:
            from collage.envs.metaworld.tasks import canonical_task

            mw = self.cfg.data.metaworld
            for key, names in (("prior_tasks", mw.prior_tasks), ("target_tasks", mw.target_tasks)):
                for name in names:
                    try:
                        canonical_task(name)
                    except UserError as err:
                        raise UserError(f"{where}: [data].{key}: {err}") from None
        check_dir_location(self.run_dir)
        check_dir_location(self.store.root)
        from collage.policy.config import warmup_note

        if note := warmup_note(self.cfg.policy.optim, self.cfg.policy.train.steps,
                               "[policy.train].steps"):
            log.warning("%s: [policy.optim]: %s", where, note)
        if self.cfg.data.files is not None:
            self._validate_files()

    def _check_devices(self) -> None:
        """A CUDA device the run would use that is not here: one line now, not a failure
        after the first stages. Ray runs are checked against the cluster's GPUs when
        their stages are placed (the driver may have none)."""
        from collage.devices import require_device

        if self.cfg.run.executor == "ray":
            return
        used = self.modalities()
        if self.cfg.policy.model.visual_features and "visual" not in used:
            used.append("visual")
        require_device(self.cfg.run.device, f"{self.cfg.path}: [run].device")
        for name in used:
            device = self.cfg.features[name].device
            if device != self.cfg.run.device:
                require_device(device, f"{self.cfg.path}: [features.{name}].device")

    def _validate_files(self) -> None:
        """Open the user's datasets (corrupt or unreadable files fail here, before the run
        folder is made) and check that they have what the methods and the policy read."""
        from collage.data import open_dataset

        files = self.cfg.data.files
        assert files is not None
        where = self.cfg.path
        for key, paths in (("prior", files.prior), ("targets", files.targets)):
            for p in paths:
                path = resolve_path(self.cfg, p).resolve()
                try:
                    self._opened[str(path)] = open_dataset(path, **self._reader_options())
                except UserError as err:
                    raise UserError(f"{where}: [data].{key}: {err}") from None
        priors = [resolve_path(self.cfg, p).resolve() for p in files.prior]
        for p in files.targets:
            target = resolve_path(self.cfg, p).resolve()
            inside = [q for q in priors if target == q or q in target.parents
                      or (q.is_file() and os.path.samefile(q, target))]
            if inside:
                raise UserError(
                    f"{where}: [data].targets: {p} is inside the prior ({inside[0]}); its "
                    "demonstrations would be retrieved for themselves. Keep targets out of "
                    "the prior's folders, or list the prior's files without it"
                )
            n = len(self._opened[str(target)])
            if n < files.target_demos:
                raise UserError(f"{where}: [data].target_demos: {p} has {n} episodes, the "
                                f"config asks for {files.target_demos}")
        uses_prior = any(not m.mix.target_only for m in self.methods)
        for path, ds in self._opened.items():
            if not len(ds):
                raise UserError(f"{where}: [data]: {path} has no episodes")
            if Path(path) not in priors or uses_prior:
                self._check_policy_inputs(ds[0], path)
            self._check_needs(ds[0], path)
            if note := ee_pos_note(ds):
                log.warning("%s: %s", path, note)
        self._check_copies(priors)
        self._check_lengths(priors)
        self._check_cameras(priors)
        self._check_prior_matches_targets()
        if self.cfg.eval.env == "libero":
            self._match_libero_tasks()

    def _match_libero_tasks(self) -> None:
        """Each target dataset's LIBERO task (by file name, else instruction) and the frame
        size its policy sees; one line when LIBERO is missing or a target matches none."""
        from collage.envs.libero import match_task, require

        files, suite = self.cfg.data.files, self.cfg.eval.suite
        assert files is not None and suite is not None
        require()
        model = self.cfg.policy.model
        for p, task in zip(files.targets, self.cfg.target_tasks, strict=True):
            ds = self._opened[str(resolve_path(self.cfg, p).resolve())]
            ep = ds[0]
            try:
                lt = match_task(suite, file=p, instruction=ep.instruction)
            except UserError as err:
                raise UserError(f"{self.cfg.path}: [data].targets: {err}") from None
            cams = [c for c in (*model.cameras, *model.visual_cameras) if c in ep.cameras]
            cams = cams or sorted(c for c, cam in ep.cameras.items() if cam.rgb is not None)
            size = int(ep.cameras[cams[0]].rgb.shape[1]) if cams else 128
            self._libero[task] = LiberoTarget(lt.name, ep.instruction, size)

    def _check_copies(self, priors: Sequence[Path]) -> None:
        """A copy of a target demonstration in the prior would be retrieved for itself at
        cost 0: refuse it (the same actions, bit for bit, are the same demonstration)."""
        files = self.cfg.data.files
        assert files is not None
        wanted: dict[str, str] = {}
        for p in files.targets:
            ds = self._opened[str(resolve_path(self.cfg, p).resolve())]
            for i in range(min(len(ds), files.target_demos)):
                wanted[actions_digest(ds[i])] = f"{p} episode {ds[i].key!r}"
        for q in priors:
            for ep in self._opened[str(q)]:
                if (twin := wanted.get(actions_digest(ep))) is not None:
                    raise UserError(
                        f"{self.cfg.path}: [data].prior: {q} episode {ep.key!r} is a copy of "
                        f"the target demonstration {twin}; it would be retrieved for itself. "
                        "Remove the target's demonstrations from the prior"
                    )

    def _targets(self) -> list[tuple[str, Dataset]]:
        """Each target file as the config names it, with the demos D_target takes."""
        files = self.cfg.data.files
        assert files is not None
        return [(p, first_episodes(self._opened[str(resolve_path(self.cfg, p).resolve())],
                                   files.target_demos)) for p in files.targets]

    def _check_lengths(self, priors: Sequence[Path]) -> None:
        """Episode lengths against [segment].min_length and the policy's frame_stack: a
        prior no target segment can match (S-DTW, "strap": a match spans at least the
        query's frames) is refused; target demos too short for the history are warned of."""
        where, cfg = self.cfg.path, self.cfg
        stack = cfg.policy.model.frame_stack
        shortest_query = cfg.segment.min_length
        for p, ds in self._targets():
            lengths = ds.lengths()
            shortest_query = min(shortest_query, int(lengths.min()))
            short = [i for i, n in enumerate(lengths) if n < max(2, stack)]
            if short:
                log.warning(
                    "%s: [data].targets: %s: %d of %d demos have fewer than %d frames "
                    "(episode %r: %d); [policy.model].frame_stack = %d repeats a demo's first "
                    "frame to fill the history, and so short a demo has little motion to "
                    "retrieve by", where, p, len(short), len(lengths), max(2, stack),
                    ds[short[0]].key, int(lengths[short[0]]), stack)
        sdtw = [s.name for s in self.sets if MODALITIES[s.modality].retrieval == "sdtw"]
        if not sdtw or cfg.retrieval.pattern != "strap":
            return
        longest = {str(q): int(self._opened[str(q)].lengths().max()) for q in priors}
        if max(longest.values()) < shortest_query:
            q, n = max(longest.items(), key=lambda kv: kv[1])
            raise UserError(
                f"{where}: [data].prior: {q}: its longest episode has {n} frame(s), fewer than "
                f"every target segment ({shortest_query} or more: [segment].min_length = "
                f"{cfg.segment.min_length}), so S-DTW retrieval ({', '.join(sdtw)}) can match "
                "nothing; use a prior of longer episodes, a smaller min_length, or "
                '[retrieval].pattern = "symmetric"')

    def _check_cameras(self, priors: Sequence[Path]) -> None:
        """The cameras each image modality averages, prior against targets: a camera the
        config names must be in every dataset; different default sets are warned of."""
        where = self.cfg.path
        for name in self.modalities():
            need = next((n for n in MODALITIES[name].needs if n in ("rgb", "depth")), None)
            if need is None:
                continue
            chosen = self.cfg.features[name].cameras
            options = self._encoding(name)["options"]
            seen: dict[str, list[str]] = {}
            for label, path in [("prior", str(q)) for q in priors] + [
                    ("targets", str(resolve_path(self.cfg, p).resolve())) for p, _ in
                    self._targets()]:
                ep = self._opened[path][0]
                has = sorted(c for c in ep.cameras if NEEDS[need].check(ep, [c], options))
                if missing := [c for c in chosen if c not in has]:
                    raise UserError(
                        f"{where}: [features.{name}].cameras: {path} (in [data].{label}): "
                        f"episode {ep.key!r} has no camera {missing[0]!r} with "
                        f"{NEEDS[need].text} (has: {', '.join(has) or 'none'})")
                seen[path] = list(chosen) or has
            if len({tuple(c) for c in seen.values()}) > 1:
                sets = "; ".join(f"{Path(p).name}: {', '.join(c)}" for p, c in seen.items())
                log.warning(
                    "%s: the %s modality averages different cameras in the prior and the "
                    "targets (%s); their embeddings compare different views. Set "
                    "[features.%s].cameras to the cameras to compare", where, name, sets, name)

    def _check_prior_matches_targets(self) -> None:
        """Absent files first (LeRobot), then every prior dataset against every target:
        action dimension, the policy's low-dim keys and cameras, fps where recorded. A
        mismatch the methods cannot train through is one line naming both; otherwise (no
        method trains on or embeds prior actions, frames resized by image_size, another
        fps) a warning."""
        files, model = self.cfg.data.files, self.cfg.policy.model
        assert files is not None
        for path, ds in self._opened.items():  # a stage would fail on them, after work
            if absent := missing_text(ds):
                raise UserError(f"{self.cfg.path}: [data]: {path}: {absent}; list the cameras "
                                "to read in [data].cameras, or convert the episodes that are "
                                "complete (collage convert --skip-missing)")
        strict = any(not m.mix.target_only for m in self.methods) or "br" in self.modalities()
        for t in files.targets:
            tds = self._opened[str(resolve_path(self.cfg, t).resolve())]
            for q in files.prior:
                qds = self._opened[str(resolve_path(self.cfg, q).resolve())]
                hard, soft = _mismatches(qds, tds, model.obs_keys, model.cameras,
                                         model.image_size)
                both = f"[data].prior {q} and [data].targets {t}"
                if hard and strict:
                    raise UserError(f"{self.cfg.path}: {both} do not match: "
                                    f"{'; '.join(hard)} (prior vs target)")
                for text in (hard if not strict else []) + soft:
                    log.warning("%s: %s: %s (prior vs target)", self.cfg.path, both, text)

    def _check_needs(self, ep: Episode, path: str) -> None:
        """Each modality a method uses against what the data carries; one line that names
        the fix when it does not."""
        for name in self.modalities():
            modality = MODALITIES[name]
            cameras = self.cfg.features[name].cameras or tuple(sorted(ep.cameras))
            options = self._encoding(name)["options"]  # the encoder's, resolved
            for need in modality.needs:
                if NEEDS[need].check(ep, cameras, options):
                    continue
                users = [m for m in self.methods if name in m.modalities(self.cfg.run.fuse)]
                names = ", ".join(m.name for m in users)
                fix = f"drop {names} from [run].methods"
                if any(m.sets == FUSE for m in users):
                    fix = (f"set [run].fuse to the modalities the data has (now "
                           f"{list(self.cfg.run.fuse)}), or {fix}")
                raise UserError(
                    f"{self.cfg.path}: [run].methods: {names} use(s) the {name} modality, "
                    f"which needs {NEEDS[need].text}; {path} has none (cameras: "
                    f"{_camera_streams(ep)}); {fix}"
                )

    def _check_policy_inputs(self, ep: Episode, path: str) -> None:
        from collage.policy.windows import episode_lowdim

        model = self.cfg.policy.model
        where = self.cfg.path
        try:
            episode_lowdim(ep, model.obs_keys, path)
        except UserError as err:
            raise UserError(f"{where}: [policy.model].obs_keys: {err}") from None
        for key, cams in (("cameras", model.cameras), ("visual_cameras", model.visual_cameras)):
            for cam in cams:
                if cam not in ep.cameras:
                    raise UserError(
                        f"{where}: [policy.model].{key}: {path}: episode {ep.key!r} has no "
                        f"camera {cam!r} (has: {', '.join(sorted(ep.cameras)) or 'none'})"
                    )

    def _reader_options(self) -> dict[str, Any]:
        """The `[data]` reader keys as `open_dataset` keywords (JSON values: the data
        stage's key hashes them)."""
        files = self.cfg.data.files
        return reader_options_for(files).overrides() if files is not None else {}

    # -- the graph ------------------------------------------------------------------------

    def _resources(self, kind: str, threads: int | None = None, *,
                   device: str | None = None) -> Resources:
        """Declared resources of a stage kind: [resources.<kind>] over the defaults (one
        thread; one GPU when the stage runs on CUDA: `device`, else [run].device for the
        policy stages, which always use it)."""
        from collage.devices import is_cuda

        own = self.cfg.resources.get(kind, StageResources())
        if device is None:
            device = self.cfg.run.device if kind in ("reference", "train", "evaluate") else "cpu"
        default_gpus = 1.0 if is_cuda(device) else 0.0
        return Resources(
            threads=threads or own.threads or 1,
            memory_gb=own.memory_gb or 0.0,
            gpus=default_gpus if own.gpus is None else own.gpus,
        )

    def plan(self) -> Plan:
        """The stage graph of the whole run (no work; user files are fingerprinted)."""
        cfg = self.cfg
        plan = Plan(Graph())
        g = plan.graph
        prior, targets = self._data_nodes(g)
        fitted = {m: self._fit(g, m, prior) for m in self.modalities()}
        prior_emb = {m: self._embed(g, m, prior, fitted[m], "prior") for m in self.modalities()}
        for task, target in targets.items():
            self._task(g, plan, task, target, prior, fitted, prior_emb)
            if cfg.eval.offline_on:
                for fold in range(self._target_demos()):
                    self._fold(g, plan, task, target, fold, prior, fitted, prior_emb)
        return plan

    def _task(self, g: Graph, plan: Plan, task: str, target: Node, prior: Node,
              fitted: Mapping[str, Node | None], prior_emb: Mapping[str, Node], *,
              fold: str = "") -> None:
        """One target's stages: segments, its embeddings, the retrieved sets, the preview,
        the weights and every method × seed's training (and rollouts). With `fold` (an
        offline fold's label) the same stages for that fold's demonstrations, without the
        preview and the rollouts."""
        cfg = self.cfg
        model = cfg.policy.model
        tag = f"{task} ({fold})" if fold else task  # what progress lines call it
        # A policy reading frozen visual features gets the embed stages of the target
        # and the prior (the visual modality's own, when encoder and options agree).
        features = self._features(g, prior, target, tag)
        segments = g.add(
            Segment(cfg.segment.epsilon, cfg.segment.min_length),
            {"target": target},
            resources=self._resources("segment"),
            label=Label(task=tag),
        )
        target_emb = {m: self._embed(g, m, target, fitted[m], tag) for m in prior_emb}
        for s in self.sets:
            inputs = {"prior": prior, "prior_emb": prior_emb[s.modality],
                      "target_emb": target_emb[s.modality], "segments": segments}
            if s.budget_from is not None:
                inputs["budget"] = plan.retrieve[(task, s.budget_from.name)]
            options = dataclasses.replace(cfg.retrieval, k=cfg.retrieval.k * s.k_scale)
            kind = MODALITIES[s.modality].retrieval
            device = cfg.run.device if RETRIEVAL_KINDS[kind].uses_device else "cpu"
            plan.retrieve[(task, s.name)] = g.add(
                Retrieve(s.name, s.modality, kind, options, model.frame_stack,
                         model.action_chunk, device),
                inputs,
                resources=self._resources("retrieve", device=device),
                label=Label(task=tag, detail=s.name),
            )
        shown = [s.name for s in self.sets
                 if RETRIEVAL_KINDS[MODALITIES[s.modality].retrieval].previewed]
        if shown and not fold:
            plan.preview[task] = g.add(
                MakePreview(task, tuple(shown)),
                {"target": target, "prior": prior, "segments": segments,
                 **{f"set:{n}": plan.retrieve[(task, n)] for n in shown}},
                resources=self._resources("preview"),
                label=Label(task=task),
            )
        for method in self.methods:
            if method.needs_weights:
                plan.weigh[(task, method.name)] = self._weigh(
                    g, plan, task, target, features, with_target=method.target_candidate,
                    tag=tag)
        for method in self.methods:
            for seed in cfg.run.seeds:
                self._train_and_eval(g, plan, task, method, seed, target, prior, features,
                                     tag=tag, rollouts=not fold)

    def _target_demos(self) -> int:
        d = self.cfg.data
        return d.metaworld.target_demos if d.metaworld is not None else d.files.target_demos  # type: ignore[union-attr]

    def _fold(self, g: Graph, plan: Plan, task: str, target: Node, fold: int, prior: Node,
              fitted: Mapping[str, Node | None], prior_emb: Mapping[str, Node]) -> None:
        """Offline evaluation's fold `fold` of `task`: the whole per-target pipeline on the
        other demonstrations (nothing it feeds sees the held-out one), every policy scored
        on the held-out demonstration."""
        label = f"fold {fold}"
        train_on = g.add(Fold(fold, held_out=False), {"data": target},
                         label=Label(task=task, detail=f"{label}: training demos"))
        held = g.add(Fold(fold, held_out=True), {"data": target},
                     label=Label(task=task, detail=f"{label}: held-out demo"))
        inner = Plan(g)  # the fold's sets, weights and trainings stay out of the report's
        self._task(g, inner, task, train_on, prior, fitted, prior_emb, fold=label)
        features = self._features(g, prior, held, f"{task} ({label}, held out)")
        for (_, method, seed), trained in inner.train.items():
            plan.offline[(task, method, seed, fold)] = g.add(
                Score(self.cfg.run.device), {"policy": trained, "held_out": held, **features},
                resources=self._resources("evaluate"),
                label=Label(task=task, method=method, seed=seed, detail=label))

    def _features(self, g: Graph, prior: Node, target: Node, task: str) -> dict[str, Node]:
        model = self.cfg.policy.model
        if not model.visual_features:
            return {}
        spec = self._encoding("visual", model.visual_features, model.visual_options)
        if model.visual_cameras:
            spec["cameras"] = tuple(model.visual_cameras)
        res = self._resources("embed", device=spec["device"])
        return {
            "features:prior": g.add(Embed(**spec), {"data": prior}, resources=res,
                                    label=Label(task="prior", detail="visual features")),
            "features:target": g.add(Embed(**spec), {"data": target}, resources=res,
                                     label=Label(task=task, detail="visual features")),
        }

    def _data_nodes(self, g: Graph) -> tuple[Node, dict[str, Node]]:
        cfg = self.cfg
        mw = cfg.data.metaworld
        if mw is not None:
            workers = cfg.run.workers
            res = self._resources("generate", max(1, workers))

            def gen(tasks: tuple[str, ...], demos: int, name: str, seed: int) -> Node:
                return g.add(
                    GenerateMetaWorld(tasks, demos, mw.image_size, mw.camera, seed, workers,
                                      name),
                    resources=res,
                    label=Label(task=name, detail=f"{len(tasks)} task(s) × {demos} demos"),
                )

            prior = gen(mw.prior_tasks, mw.prior_demos, "prior", mw.seed)
            targets = {t: gen((t,), mw.target_demos, t, mw.seed) for t in mw.target_tasks}
            if mw.control_demos:  # the positive control: the targets' own tasks join it
                control = gen(mw.target_tasks, mw.control_demos, "control",
                              mw.resolved_control_seed)
                prior = g.add(
                    Combine("prior+control"),
                    {"part:0": prior, "part:1": control,
                     **{f"target:{t}": n for t, n in targets.items()}},
                    label=Label(task="prior", detail="prior + control"),
                )
            return prior, targets
        files = cfg.data.files
        assert files is not None
        reader = self._reader_options()

        def opened(p: str) -> tuple[str, Dataset]:  # validate() opened them already
            from collage.data import open_dataset

            path = str(resolve_path(cfg, p).resolve())
            return path, self._opened.get(path) or open_dataset(path, **reader)

        parts = [opened(p) for p in files.prior]
        fingerprint = concat_datasets([d for _, d in parts], "prior").fingerprint
        prior = g.add(
            UserFiles(tuple(p for p, _ in parts), reader, 0, fingerprint),
            label=Label(task="prior", detail="user files"),
        )
        targets = {}
        for p, task in zip(files.targets, cfg.target_tasks, strict=True):
            path, ds = opened(p)
            chosen = first_episodes(ds, files.target_demos)
            targets[task] = g.add(
                UserFiles((path,), reader, files.target_demos, chosen.fingerprint),
                label=Label(task=task, detail="user files"),
            )
        return prior, targets

    def _encoding(self, modality: str, encoder: str = "",
                  options: Mapping[str, Any] | None = None) -> dict[str, Any]:
        """A fit or embed stage's fields: the modality's encoder (or `encoder` with
        `options`), its options resolved to the whole config, its code revision and its
        device, so a changed default, a revised encoder or another device changes the
        stage's key."""
        from collage.features.registry import encoder_class

        enc = self.cfg.features[modality]
        cameras = enc.cameras
        mw = self.cfg.data.metaworld
        if not cameras and mw is not None and mw.camera:
            cameras = (mw.camera,)
        family = MODALITIES[modality].feature
        name = encoder or enc.encoder
        cls = encoder_class(family, name)
        config = cls.config_from_options(**dict(enc.options if options is None else options))
        return {"modality": modality, "family": family, "encoder": name,
                "options": dataclasses.asdict(config), "cameras": tuple(cameras),
                "revision": cls.revision, "device": enc.device}

    def _fit(self, g: Graph, modality: str, prior: Node) -> Node | None:
        from collage.features.registry import encoder_class

        spec = self._encoding(modality)
        if not encoder_class(spec["family"], spec["encoder"]).trainable:
            return None
        return g.add(FitEncoder(**spec), {"prior": prior},
                     resources=self._resources("fit", device=spec["device"]),
                     label=Label(task="prior", detail=modality))

    def _embed(self, g: Graph, modality: str, data: Node, fitted: Node | None,
               name: str) -> Node:
        inputs = {"data": data, **({"encoder": fitted} if fitted is not None else {})}
        spec = self._encoding(modality)
        return g.add(Embed(**spec), inputs, resources=self._resources("embed",
                                                                       device=spec["device"]),
                     label=Label(task=name, detail=modality))

    def _weigh(self, g: Graph, plan: Plan, task: str, target: Node,
               features: Mapping[str, Node], *, with_target: bool, tag: str = "") -> Node:
        """One reference policy per fused modality (shared by every weighted method) and,
        with the fallback candidate, one for D_target alone; then the softmax."""
        from collage.weighting import TARGET

        cfg = self.cfg
        fused = list(cfg.run.fuse)
        res = self._resources("reference")
        reference = dataclasses.replace(cfg.weighting, workers=1, threads_per_worker=res.threads)
        model, optim = cfg.policy.model, cfg.policy.optim
        device = cfg.run.device
        refs = {
            m: g.add(Reference(m, model, optim, reference, device),
                     {"target": target, "set": plan.retrieve[(task, m)], **features},
                     resources=res, label=Label(task=tag or task, detail=m))
            for m in fused
        }
        if with_target:
            refs[TARGET] = g.add(Reference(TARGET, model, optim, reference, device),
                                 {"target": target, **features}, resources=res,
                                 label=Label(task=tag or task, detail="target (leave-one-out)"))
        return g.add(Weigh(tuple(refs), model, optim, reference),
                     {f"ref:{m}": n for m, n in refs.items()},
                     label=Label(task=tag or task, detail=", ".join(refs)))

    def _train_and_eval(self, g: Graph, plan: Plan, task: str, method: Method, seed: int,
                        target: Node, prior: Node, features: Mapping[str, Node], *,
                        tag: str = "", rollouts: bool = True) -> None:
        cfg = self.cfg
        pol = cfg.policy
        res = self._resources("train")
        train_cfg = dataclasses.replace(pol.train, seed=seed, device=cfg.run.device,
                                        num_threads=res.threads)
        sets = method.retrieved_sets(cfg.run.fuse)
        inputs: dict[str, Node] = {"target": target, **features}
        inputs |= {f"set:{s.name}": plan.retrieve[(task, s.name)] for s in sets}
        if method.needs_weights:
            inputs["weights"] = plan.weigh[(task, method.name)]
        if method.mix.uses_prior:
            inputs["prior"] = prior
        label = Label(task=tag or task, method=method.name, seed=seed)
        snapshots = cfg.eval.snapshot_steps(pol.train.steps) if rollouts else ()
        trained = g.add(
            Train(method.mixing, tuple(s.name for s in sets), pol.profile, pol.model, pol.optim,
                  train_cfg, snapshots),
            inputs, resources=res, label=label,
        )
        plan.train[(task, method.name, seed)] = trained
        if cfg.eval.env == "none" or not rollouts:
            return
        evaluation = self._evaluation(task)
        ev_res = self._resources("evaluate", max(1, cfg.run.workers))
        plan.evaluate[(task, method.name, seed)] = g.add(
            evaluation, {"policy": trained}, resources=ev_res, label=label)
        episodes = cfg.eval.curve_episodes or cfg.eval.episodes
        for step in snapshots:
            plan.curve[(task, method.name, seed, step)] = g.add(
                dataclasses.replace(evaluation, step=step, episodes=episodes),
                {"policy": trained}, resources=ev_res,
                label=dataclasses.replace(label, detail=f"step {step}"))

    def _evaluation(self, task: str) -> Evaluate:
        """The rollouts of one target task, in the simulator `[eval].env` names."""
        cfg, ev = self.cfg, self.cfg.eval
        common = {"episodes": ev.episodes, "seed": ev.seed, "workers": cfg.run.workers,
                  "device": cfg.run.device}
        if ev.env == "libero":
            from collage.envs.libero import MAX_STEPS

            assert ev.suite is not None and cfg.data.files is not None
            lt = self._libero[task]
            return Evaluate("libero", lt.task, max_steps=ev.max_steps or MAX_STEPS[ev.suite],
                            image_size=lt.image_size, suite=ev.suite,
                            image_orientation=cfg.data.files.image_orientation,
                            instruction=lt.instruction, settle_steps=ev.settle_steps,
                            video=ev.video, **common)
        mw = cfg.data.metaworld
        assert mw is not None
        return Evaluate("metaworld", task, max_steps=ev.max_steps or 500,
                        image_size=mw.image_size, video=ev.video, **common)

    # -- running ---------------------------------------------------------------------------

    def run(self, plan: Plan | None = None) -> RunResults:
        """Run (or resume) every stage; write results.json; return the results."""
        cfg = self.cfg
        plan = plan or self.plan()
        self.run_dir.mkdir(parents=True, exist_ok=True)
        with atomic_file(self.run_dir / "config.toml", overwrite=True) as tmp:
            tmp.write_text(cfg.text)
        started = _now()
        outputs: dict[str, StageOutput] = {}
        evaluations = {n.key for n in (*plan.evaluate.values(), *plan.curve.values(),
                                       *plan.offline.values())}

        def on_event(e: Event) -> None:
            self._progress(e)
            if e.output is not None:
                outputs[e.node.key] = e.output
                if e.node.key in evaluations:  # a partial report is possible at any time
                    self.collect(plan, outputs, started).save(self.run_dir)

        backend = make_backend(cfg.run.executor, cpus=cfg.run.cpus,
                               memory_gb=cfg.run.memory_gb, ray_address=cfg.run.ray_address,
                               retries=cfg.run.retries)
        outputs = run_graph(plan.graph, self.store, backend, on_event=on_event,
                            retries=cfg.run.retries)
        results = self.collect(plan, outputs, started, finished=_now())
        results.save(self.run_dir)
        return results

    def collect(self, plan: Plan, outputs: Mapping[str, StageOutput], started: str = "",
                finished: str = "") -> RunResults:
        """RunResults from the finished stages, in graph order (the same whatever order
        the executor finished them in)."""
        cfg = self.cfg
        res = RunResults(
            name=cfg.run.name, config_text=cfg.text, config=cfg.to_dict(),
            versions=package_versions(), tasks=list(cfg.target_tasks),
            methods=list(cfg.run.methods), seeds=list(cfg.run.seeds),
            started=started, finished=finished,
        )
        mw = cfg.data.metaworld
        if mw is not None and mw.control_demos:
            res.notes.append(
                f"Positive control: the prior also holds {mw.control_demos} demonstrations of "
                f"each target task itself (generated from seed {mw.resolved_control_seed}; "
                f"D_target from seed {mw.seed}), so retrieval can find the target's own task.")
        read = stages.read_json
        for (task, name), node in plan.retrieve.items():
            if node.key in outputs:
                s = read(outputs[node.key].file(stages.SUMMARY))
                res.compositions.append(Composition(task, name, s["by_task"], int(s["frames"]),
                                                    tuple(s.get("notes", ()))))
        res.precision = self._set_precisions(plan, outputs)
        for (task, method), node in plan.weigh.items():
            if node.key in outputs:
                doc = read(outputs[node.key].file(stages.WEIGHTS))
                res.weights.append(TaskWeights(task, cfg.weighting.seed, doc["weights"],
                                               doc.get("scores", {}), method))
        for (task, method, seed), node in plan.evaluate.items():
            if node.key in outputs:
                doc = read(outputs[node.key].file(stages.EVAL))
                res.evaluations.append(EvalRecord.from_eval(task, method, seed, doc,
                                                            cfg.policy.train.steps))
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
                res.stage_times.append(StageTime(
                    node.kind, out.seconds, out.cached, node.key, lab.task, lab.method,
                    lab.seed, lab.detail, out.cpu_seconds))
        return res

    def _set_precisions(self, plan: Plan, outputs: Mapping[str, StageOutput]
                        ) -> list[SetPrecision]:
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
                self._labels[prior_node.key] = PriorLabels.of(stages.open_data(prior_out.path))
            labels = self._labels[prior_node.key]
            chosen = relevant_tasks(task, relevant, labels,
                                    self._own_task(task, node.input("segments"), outputs))
            if chosen is None:
                continue
            key = (node.key, chosen[0])
            if key not in self._precision:
                matches = read_matches(done.file(stages.MATCHES))
                self._precision[key] = set_precision(task, name, matches, labels, *chosen)
            out.append(self._precision[key])
        return out

    def _own_task(self, task: str, segments: Node, outputs: Mapping[str, StageOutput]
                  ) -> str | None:
        """The task label of a target's own demonstrations (Meta-World: its name)."""
        if self.cfg.data.metaworld is not None:
            return task
        target = segments.input("target")
        if target.key not in self._own_tasks and target.key in outputs:
            ds = stages.open_data(outputs[target.key].path)
            self._own_tasks[target.key] = ds[0].task if len(ds) else task
        return self._own_tasks.get(target.key)

    # -- dry run ---------------------------------------------------------------------------

    def dry_run(self, plan: Plan | None = None) -> list[DryRunRow]:
        """Every stage of the graph: its key, whether the cache has it, its resources."""
        plan = plan or self.plan()
        return [
            DryRunRow(n.kind, n.label.text(), n.key,
                      self.store.lookup(n.kind, n.key) is not None, n.resources,
                      [dep.key for _, dep in n.inputs])
            for n in plan.graph
        ]


@dataclass(frozen=True)
class LiberoTarget:
    """A target dataset's LIBERO task, its instruction and its frames' size."""

    task: str
    instruction: str
    image_size: int


@dataclass(frozen=True)
class DryRunRow:
    kind: str
    label: str
    key: str
    cached: bool
    resources: Resources
    inputs: Sequence[str]


def _mismatches(prior: Dataset, target: Dataset, obs_keys: Sequence[str],
                cameras: Sequence[str], image_size: int) -> tuple[list[str], list[str]]:
    """(what training on both cannot bridge, what it can) between two datasets' first
    episodes: shapes only, no pixels are read."""
    p, t = prior[0], target[0]
    hard, soft = [], []
    pa, ta = p.actions.shape[1:], t.actions.shape[1:]
    if pa != ta:
        hard.append(f"actions are {_dims(pa)} vs {_dims(ta)}")
    for key in obs_keys:
        shapes = [ep.ee_pos.shape[1:] if key == "ee_pos" else
                  (ep.low_dim[key].shape[1:] if key in ep.low_dim else None) for ep in (p, t)]
        if shapes[0] != shapes[1]:
            hard.append(f"obs key {key!r} is " + " vs ".join(
                "absent" if s is None else _dims(s) for s in shapes))
    for cam in cameras:
        sizes = [tuple(ep.cameras[cam].rgb.shape[1:3]) if cam in ep.cameras
                 and ep.cameras[cam].rgb is not None else None for ep in (p, t)]
        if sizes[0] == sizes[1]:
            continue
        text = f"camera {cam!r} is " + " vs ".join(
            "absent" if s is None else "x".join(map(str, s)) for s in sizes)
        (soft if image_size and None not in sizes else hard).append(
            text + (f" (both resized to {image_size}x{image_size})" if image_size else ""))
    pf, tf = prior.meta.get("fps"), target.meta.get("fps")
    if pf and tf and abs(float(pf) - float(tf)) > 1e-6:
        soft.append(f"recorded at {float(pf):g} vs {float(tf):g} fps (an action chunk or a "
                    "retrieved segment spans different times)")
    return hard, soft


def _dims(shape: Sequence[int]) -> str:
    return "x".join(map(str, shape)) + "-d" if shape else "scalar"



def _camera_streams(ep: Episode) -> str:
    if not ep.cameras:
        return "none"
    parts = []
    for name, cam in sorted(ep.cameras.items()):
        streams = [s for s in ("rgb", "depth", "segmentation") if getattr(cam, s) is not None]
        parts.append(f"{name}: {'+'.join(streams) or 'nothing'}")
    return "; ".join(parts)
