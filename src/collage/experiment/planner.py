"""The stage graph of `collage run`: one node per data set, encoder fit, embedding,
segmentation, retrieved set, reference policy, weighting, trained policy, evaluation,
offline fold and preview (collage.experiment.stages), keyed by content, nothing run."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from collage.data.episode import Dataset
from collage.errors import UserError
from collage.experiment.config import StageResources
from collage.experiment.context import RunPart, Source
from collage.experiment.graph import Graph, Label, Node, Resources
from collage.experiment.methods import Method
from collage.experiment.stages.common import concat_datasets, first_episodes
from collage.experiment.stages.data import Combine, Fold, GenerateMetaWorld, UserFiles
from collage.experiment.stages.evaluate import Evaluate, Score
from collage.experiment.stages.features import Embed, FitEncoder, JoinEmbeddings
from collage.experiment.stages.policy import Reference, Train, Weigh
from collage.experiment.stages.preview import MakePreview
from collage.experiment.stages.retrieval import (
    ProjectPrior,
    Retrieve,
    Segment,
    frames_read_by,
)
from collage.modalities import MODALITIES
from collage.retrieval.kinds import RETRIEVAL_KINDS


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
    folds: int = 0  # the offline evaluation's leave-one-out folds per target (0: off)
    offline_only: frozenset[str] = frozenset()  # keys of the stages only the folds need

    def offline_cost(self) -> str:
        """What the offline evaluation adds to this plan, in stages and trainings ("" when
        it is off): said before it runs, since its folds multiply the per-target work."""
        extra = [n for n in self.graph if n.key in self.offline_only]
        if not extra:
            return ""
        total, rest = len(self.graph), len(self.graph) - len(extra)
        kinds = {k: sum(n.kind == k for n in extra) for k in ("reference", "train", "score")}
        return (
            f"Offline evaluation ([eval].offline; on by default with env = 'none'): "
            f"{self.folds} leave-one-out fold(s) per target add {len(extra)} of the "
            f"{total} stages ({kinds['train']} trainings, {kinds['reference']} reference "
            f"policies, {kinds['score']} scores), {total / max(rest, 1):.1f}x the {rest} "
            "stages of the rest. [eval].offline_folds = k runs k folds; "
            "[eval].offline = false none."
        )

    def until(self, kind: str) -> Plan:
        """The same plan with only the stages of `kind` and what they need in its graph
        (`collage run --until`: e.g. retrieval and weights, before paying for training)."""
        keys = [n.key for n in self.graph if n.kind == kind]
        if not keys:
            kinds = sorted({n.kind for n in self.graph})
            raise UserError(
                f"--until {kind}: this run has no {kind} stage (it has: {', '.join(kinds)})"
            )
        return dataclasses.replace(self, graph=self.graph.upstream_of(keys))


class Planner(RunPart):
    """Builds a run's `Plan` from its context (after `DataChecks.validate`, whose opened
    datasets and LIBERO matches it reads)."""

    def plan(self) -> Plan:
        """The stage graph of the whole run (no work; user files are fingerprinted)."""
        cfg = self.cfg
        plan = Plan(Graph())
        g = plan.graph
        self._prior_episodes = 0  # the prior's episodes, which sharding splits
        prior, targets = self._data_nodes(g)
        fitted = {m: self._fit(g, m, prior) for m in self.modalities()}
        prior_emb = {m: self._embed(g, m, prior, fitted[m], "prior") for m in self.modalities()}
        plan.folds = cfg.eval.folds(cfg.target_demos)
        offline: set[str] = set()
        for task, target in targets.items():
            self._task(g, plan, task, target, prior, fitted, prior_emb)
            before = {n.key for n in g}
            for fold in range(plan.folds):
                self._fold(g, plan, task, target, fold, prior, fitted, prior_emb)
            offline |= {n.key for n in g} - before
        plan.offline_only = frozenset(offline)
        return plan

    def _resources(
        self, kind: str, threads: int | None = None, *, device: str | None = None
    ) -> Resources:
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

    def _task(
        self,
        g: Graph,
        plan: Plan,
        task: str,
        target: Node,
        prior: Node,
        fitted: Mapping[str, Node | None],
        prior_emb: Mapping[str, Node],
        *,
        fold: str = "",
    ) -> None:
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
            Segment(**dataclasses.asdict(cfg.segment.params())),
            {"target": target},
            resources=self._resources("segment"),
            label=Label(task=tag),
        )
        target_emb = {m: self._embed(g, m, target, fitted[m], tag) for m in prior_emb}
        for s in self.sets:
            inputs = {
                "prior": prior,
                "prior_emb": prior_emb[s.modality],
                "target_emb": target_emb[s.modality],
                "segments": segments,
            }
            if s.budget_from is not None:
                inputs["budget"] = plan.retrieve[(task, s.budget_from.name)]
            options = dataclasses.replace(cfg.retrieval, k=cfg.retrieval.k * s.k_scale)
            kind = MODALITIES[s.modality].retrieval
            if RETRIEVAL_KINDS[kind].prunable and options.prune_dims:
                # one projection per prior store, shared by every target and set
                inputs["projection"] = g.add(
                    ProjectPrior(options.prune_dims),
                    {"prior_emb": prior_emb[s.modality]},
                    resources=self._resources("retrieve"),
                    label=Label(task="prior", detail=f"{s.modality} projection"),
                )
            device = cfg.run.device if RETRIEVAL_KINDS[kind].uses_device else "cpu"
            plan.retrieve[(task, s.name)] = g.add(
                Retrieve(
                    s.name,
                    s.modality,
                    kind,
                    options,
                    model.frame_stack,
                    model.action_chunk,
                    device,
                    RETRIEVAL_KINDS[kind].revision,
                    frames_read_by(model),
                ),
                inputs,
                resources=self._resources("retrieve", device=device),
                label=Label(task=tag, detail=s.name),
            )
        kind_of = {s.name: MODALITIES[s.modality].retrieval for s in self.sets}
        shown = [s.name for s in self.sets if RETRIEVAL_KINDS[kind_of[s.name]].previewed]
        if shown and not fold:
            plan.preview[task] = g.add(
                MakePreview(
                    task,
                    tuple(shown),
                    tuple(kind_of[n] for n in shown),
                    cfg.retrieval.pattern,
                    cfg.segment.preview,
                ),
                {
                    "target": target,
                    "prior": prior,
                    "segments": segments,
                    **{f"set:{n}": plan.retrieve[(task, n)] for n in shown},
                },
                resources=self._resources("preview"),
                label=Label(task=task),
            )
        for method in self.methods:
            if method.needs_weights:
                plan.weigh[(task, method.name)] = self._weigh(
                    g, plan, task, target, features, with_target=method.target_candidate, tag=tag
                )
        for method in self.methods:
            for seed in cfg.run.seeds:
                self._train_and_eval(
                    g, plan, task, method, seed, target, prior, features, tag=tag, rollouts=not fold
                )

    def _fold(
        self,
        g: Graph,
        plan: Plan,
        task: str,
        target: Node,
        fold: int,
        prior: Node,
        fitted: Mapping[str, Node | None],
        prior_emb: Mapping[str, Node],
    ) -> None:
        """Offline evaluation's fold `fold` of `task`: the whole per-target pipeline on the
        other demonstrations (nothing it feeds sees the held-out one), every policy scored
        on the held-out demonstration."""
        label = f"fold {fold}"
        train_on = g.add(
            Fold(fold, held_out=False),
            {"data": target},
            label=Label(task=task, detail=f"{label}: training demos"),
        )
        held = g.add(
            Fold(fold, held_out=True),
            {"data": target},
            label=Label(task=task, detail=f"{label}: held-out demo"),
        )
        inner = Plan(g)  # the fold's sets, weights and trainings stay out of the report's
        self._task(g, inner, task, train_on, prior, fitted, prior_emb, fold=label)
        features = self._features(g, prior, held, f"{task} ({label}, held out)")
        for (_, method, seed), trained in inner.train.items():
            plan.offline[(task, method, seed, fold)] = g.add(
                Score(self.cfg.run.device),
                {"policy": trained, "held_out": held, **features},
                resources=self._resources("evaluate"),
                label=Label(task=task, method=method, seed=seed, detail=label),
            )

    def _features(self, g: Graph, prior: Node, target: Node, task: str) -> dict[str, Node]:
        model = self.cfg.policy.model
        if not model.visual_features:
            return {}
        spec = self._encoding("visual", model.visual_features, model.visual_options)
        if model.visual_cameras:
            spec["cameras"] = tuple(model.visual_cameras)
        return {
            "features:prior": self._embed_node(
                g, spec, {"data": prior}, "prior", "visual features"
            ),
            "features:target": self._embed_node(g, spec, {"data": target}, task, "visual features"),
        }

    def _data_nodes(self, g: Graph) -> tuple[Node, dict[str, Node]]:
        cfg = self.cfg
        mw = cfg.data.metaworld
        if mw is not None:
            workers = cfg.run.workers
            res = self._resources("generate", max(1, workers))

            def gen(tasks: tuple[str, ...], demos: int, name: str, seed: int) -> Node:
                return g.add(
                    GenerateMetaWorld(tasks, demos, mw.image_size, mw.camera, seed, workers, name),
                    resources=res,
                    label=Label(task=name, detail=f"{len(tasks)} task(s) × {demos} demos"),
                )

            prior = gen(mw.prior_tasks, mw.prior_demos, "prior", mw.seed)
            self._prior_episodes = (
                len(mw.prior_tasks) * mw.prior_demos + len(mw.target_tasks) * mw.control_demos
            )
            targets = {t: gen((t,), mw.target_demos, t, mw.seed) for t in mw.target_tasks}
            if mw.control_demos:  # the positive control: the targets' own tasks join it
                control = gen(
                    mw.target_tasks, mw.control_demos, "control", mw.resolved_control_seed
                )
                prior = g.add(
                    Combine("prior+control"),
                    {
                        "part:0": prior,
                        "part:1": control,
                        **{f"target:{t}": n for t, n in targets.items()},
                    },
                    label=Label(task="prior", detail="prior + control"),
                )
            return prior, targets
        files = cfg.data.files
        assert files is not None
        reader = self._reader_options()

        def opened(src: Source) -> Dataset:  # validate() opened them already
            from collage.data import open_dataset

            return self._opened.get(src.where) or open_dataset(src.path, **src.reader)

        def own(sources: Sequence[Source]) -> tuple[dict[str, Any], ...]:
            # per path, the entry's own reader keys; () where no entry has any, so a config
            # of plain paths keeps its data stages' keys
            return tuple(s.own for s in sources) if any(s.own for s in sources) else ()

        parts = [opened(src) for src in self.ctx.prior]
        self._prior_episodes = sum(len(d) for d in parts)
        fingerprint = concat_datasets(parts, "prior").fingerprint
        prior = g.add(
            UserFiles(
                tuple(str(s.path) for s in self.ctx.prior),
                reader,
                0,
                fingerprint,
                own(self.ctx.prior),
            ),
            label=Label(task="prior", detail="user files"),
        )
        targets = {}
        for src, task in zip(self.ctx.targets, cfg.target_tasks, strict=True):
            chosen = first_episodes(opened(src), files.target_demos)
            targets[task] = g.add(
                UserFiles(
                    (str(src.path),), reader, files.target_demos, chosen.fingerprint, own([src])
                ),
                label=Label(task=task, detail="user files"),
            )
        return prior, targets

    def _fit(self, g: Graph, modality: str, prior: Node) -> Node | None:
        from collage.features.registry import encoder_class

        spec = self._encoding(modality)
        if not encoder_class(spec["family"], spec["encoder"]).trainable:
            return None
        return g.add(
            FitEncoder(**spec),
            {"prior": prior},
            resources=self._resources("fit", device=spec["device"]),
            label=Label(task="prior", detail=modality),
        )

    def _embed(self, g: Graph, modality: str, data: Node, fitted: Node | None, name: str) -> Node:
        inputs = {"data": data, **({"encoder": fitted} if fitted is not None else {})}
        return self._embed_node(g, self._encoding(modality), inputs, name, modality)

    def _embed_node(
        self, g: Graph, spec: dict, inputs: dict[str, Node], name: str, detail: str
    ) -> Node:
        """An embed stage; the prior's, with [features].shard_episodes, as one stage per
        episode range and the join that makes them one store (a per-episode encoder's
        one row per episode is cheap, and stays one stage)."""
        from collage.features.registry import encoder_class

        res = self._resources("embed", device=spec["device"])
        label = Label(task=name, detail=detail)
        per = self.cfg.sharding.shard_episodes
        n = self._prior_episodes
        if (
            name != "prior"
            or not per
            or n <= per
            or encoder_class(spec["family"], spec["encoder"]).per_episode
        ):
            return g.add(Embed(**spec), inputs, resources=res, label=label)
        parts = {}
        for i, a in enumerate(range(0, n, per)):
            b = min(n, a + per)
            parts[f"part:{i:03d}"] = g.add(
                Embed(**spec, episodes=(a, b)),
                inputs,
                resources=res,
                label=Label(task=name, detail=f"{detail}, episodes {a}-{b}"),
            )
        return g.add(JoinEmbeddings(spec["modality"]), parts, label=label)

    def _weigh(
        self,
        g: Graph,
        plan: Plan,
        task: str,
        target: Node,
        features: Mapping[str, Node],
        *,
        with_target: bool,
        tag: str = "",
    ) -> Node:
        """One reference policy per fused modality (shared by every weighted method) and,
        with the fallback candidate, one for D_target alone; then the softmax."""
        from collage.weighting import TARGET

        cfg = self.cfg
        fused = list(cfg.run.fuse)
        res = self._resources("reference")
        reference = dataclasses.replace(cfg.weighting, workers=1, threads_per_worker=res.threads)
        trained = reference.for_references()  # a new T or score scale reuses the references
        model, optim = cfg.policy.model, cfg.policy.optim
        device = cfg.run.device
        refs = {
            m: g.add(
                Reference(m, model, optim, trained, device),
                {"target": target, "set": plan.retrieve[(task, m)], **features},
                resources=res,
                label=Label(task=tag or task, detail=m),
            )
            for m in fused
        }
        if with_target:
            refs[TARGET] = g.add(
                Reference(TARGET, model, optim, trained, device),
                {"target": target, **features},
                resources=res,
                label=Label(task=tag or task, detail="target (leave-one-out)"),
            )
        # per-dimension scores divide by the target's action width, which the weigh stage
        # reads off the target then (an input only then: the paper's keys stay)
        scaled = {"target": target} if reference.score_scale == "per-dimension" else {}
        return g.add(
            Weigh(tuple(refs), model, optim, reference),
            {**{f"ref:{m}": n for m, n in refs.items()}, **scaled},
            label=Label(task=tag or task, detail=", ".join(refs)),
        )

    def _train_and_eval(
        self,
        g: Graph,
        plan: Plan,
        task: str,
        method: Method,
        seed: int,
        target: Node,
        prior: Node,
        features: Mapping[str, Node],
        *,
        tag: str = "",
        rollouts: bool = True,
    ) -> None:
        cfg = self.cfg
        pol = cfg.policy
        res = self._resources("train")
        train_cfg = dataclasses.replace(
            pol.train, seed=seed, device=cfg.run.device, num_threads=res.threads
        )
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
            Train(
                method.mixing,
                tuple(s.name for s in sets),
                pol.profile,
                pol.model,
                pol.optim,
                train_cfg,
                snapshots,
            ),
            inputs,
            resources=res,
            label=label,
        )
        plan.train[(task, method.name, seed)] = trained
        if cfg.eval.env == "none" or not rollouts:
            return
        evaluation = self._evaluation(task)
        ev_res = self._resources("evaluate", max(1, cfg.run.workers))
        plan.evaluate[(task, method.name, seed)] = g.add(
            evaluation, {"policy": trained}, resources=ev_res, label=label
        )
        episodes = cfg.eval.curve_episodes or cfg.eval.episodes
        for step in snapshots:
            plan.curve[(task, method.name, seed, step)] = g.add(
                dataclasses.replace(evaluation, step=step, episodes=episodes),
                {"policy": trained},
                resources=ev_res,
                label=dataclasses.replace(label, detail=f"step {step}"),
            )

    def _evaluation(self, task: str) -> Evaluate:
        """The rollouts of one target task, in the simulator `[eval].env` names."""
        cfg, ev = self.cfg, self.cfg.eval
        common = {
            "episodes": ev.episodes,
            "seed": ev.seed,
            "workers": cfg.run.workers,
            "device": cfg.run.device,
        }
        if ev.env == "libero":
            from collage.envs.libero import MAX_STEPS

            assert ev.suite is not None and cfg.data.files is not None
            lt = self._libero[task]
            return Evaluate(
                "libero",
                lt.task,
                max_steps=ev.max_steps or MAX_STEPS[ev.suite],
                image_size=lt.image_size,
                suite=ev.suite,
                image_orientation=cfg.data.files.image_orientation,
                instruction=lt.instruction,
                settle_steps=ev.settle_steps,
                video=ev.video,
                **common,
            )
        mw = cfg.data.metaworld
        assert mw is not None
        return Evaluate(
            "metaworld",
            task,
            max_steps=ev.max_steps or 500,
            image_size=mw.image_size,
            video=ev.video,
            **common,
        )
