"""Policy stages: reference policies and COLLAGE's weights, final-policy training."""

from __future__ import annotations

import dataclasses
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from collage.experiment.graph import Stage, keyed_unless_default, stage
from collage.experiment.stages.common import (
    EMBED_INFO,
    POLICY_DIR,
    REFERENCE,
    RETRIEVED,
    WEIGHTS,
    open_data,
    read_json,
    write_json,
)
from collage.policy.config import ModelConfig, OptimConfig, ReferenceConfig, TrainConfig


def frozen_features(inputs: Mapping[str, Path]) -> Any:
    """The target's and the prior's embedding stores for a model with visual_features
    (inputs features:target and features:prior: embed stages), else None."""
    if "features:target" not in inputs:
        return None
    from collage.policy.frozen import FrozenFeatures

    def store(stage_dir: Path) -> str:
        return str(stage_dir / read_json(stage_dir / EMBED_INFO)["folder"])

    return FrozenFeatures(
        target=store(inputs["features:target"]), prior=store(inputs["features:prior"])
    )


@stage("reference", cost=5.0)
class Reference(Stage):
    """One retrieved set's reference policy: trained on the set alone, it scores the
    target demonstrations' log-likelihood at the scoring epochs (paper §3.2). Modality
    "target" is the fallback candidate D_target alone, scored leave-one-out.

    Inputs: target, set; features:target and features:prior (embed stages) when the model
    reads frozen visual features. It trains on `device` ([run].device; the GPU its stage
    reserves when that is CUDA)."""

    modality: str
    model: ModelConfig
    optim: OptimConfig
    reference: ReferenceConfig
    device: str = keyed_unless_default("cpu")  # in the key unless "cpu" (keys as before)

    def run(self, inputs: Mapping[str, Path], work: Path) -> None:
        from collage.data import open_dataset
        from collage.policy.text import resolve_text_encoder
        from collage.weighting import (
            TARGET,
            pool_folds,
            prepare_reference,
            prepare_target_folds,
            run_reference,
        )

        target = open_data(inputs["target"])
        text = resolve_text_encoder("language")
        features = frozen_features(inputs)
        if self.modality == TARGET:  # the candidate D_target alone, leave-one-out
            folds = prepare_target_folds(
                target,
                self.model,
                self.reference,
                text,
                self.optim,
                features=features,
                device=self.device,
            )
            result = pool_folds([run_reference(j) for j in folds], self.reference.reduction)
        else:
            job = prepare_reference(
                self.modality,
                open_dataset(inputs["set"] / RETRIEVED),
                target,
                self.model,
                self.reference,
                text,
                self.optim,
                features=features,
                device=self.device,
            )
            result = run_reference(job)
        # Wall-clock seconds stay in the stage record: outputs are the same bytes each run.
        write_json(
            work / REFERENCE,
            {k: v for k, v in dataclasses.asdict(result).items() if k != "seconds"},
        )


@stage("weigh", cost=0.1)
class Weigh(Stage):
    """w = softmax(S / T) over the reference policies' scores (inputs ref:<modality>; and
    target, with `[weighting].score_scale = "per-dimension"`: S / its action width)."""

    modalities: tuple[str, ...]
    model: ModelConfig
    optim: OptimConfig
    reference: ReferenceConfig

    def run(self, inputs: Mapping[str, Path], work: Path) -> None:
        from collage.weighting import ReferenceResult, combine

        refs = [
            ReferenceResult(**{"seconds": 0.0, **read_json(inputs[f"ref:{m}"] / REFERENCE)})
            for m in self.modalities
        ]
        for r in refs:
            r.epoch_scores = {int(e): s for e, s in r.epoch_scores.items()}
        action_dim = 0
        if self.reference.score_scale == "per-dimension":
            action_dim = int(open_data(inputs["target"])[0].actions.shape[1])
        doc = combine(refs, self.model, self.reference, self.optim, action_dim=action_dim).to_json()
        for r in doc["references"]:
            r.pop("seconds", None)
        write_json(work / WEIGHTS, doc)


def read_weights(stage_dir: Path) -> dict[str, float]:
    return {k: float(v) for k, v in read_json(stage_dir / WEIGHTS)["weights"].items()}


@stage("train", version=3, cost=10.0)
class Train(Stage):
    """The final policy of one method and seed (a checkpoint folder, `policy/`:
    collage.policy.checkpoint); resumes from its own checkpoints. Version 3: safetensors
    and JSON instead of a torch pickle, snapshots as checkpoint folders.

    `snapshots`: steps before the last whose model is kept too (`[eval].at_steps`): a
    learning curve's points are checkpoints of this one training, so every point shares
    its learning-rate schedule (warm-up and cosine over `train.steps`).

    Inputs: target; set:<name> for each retrieved set; weights (weighted mixing); prior
    (prior mixing); features:target and features:prior (frozen visual features)."""

    mixing: str  # a mixing of collage.policy.mixing
    sets: tuple[str, ...]
    profile: str
    model: ModelConfig
    optim: OptimConfig
    train: TrainConfig
    snapshots: tuple[int, ...] = ()

    def run(self, inputs: Mapping[str, Path], work: Path) -> None:
        from collage.data import open_dataset
        from collage.policy.checkpoint import is_checkpoint
        from collage.policy.config import TrainDataConfig, TrainRunConfig
        from collage.policy.mixing import MIXINGS
        from collage.policy.train import train_final

        out = work / POLICY_DIR
        if is_checkpoint(out):
            return  # trained before an interruption; only the stage record was missing
        if out.exists() and not list((out / "checkpoints").glob("step_*.pt")):
            shutil.rmtree(out)  # interrupted before its first checkpoint: start it afresh
        from collage.weighting import TARGET

        mixing = MIXINGS[self.mixing]
        sets = [inputs[f"set:{s}"] / RETRIEVED for s in self.sets]
        weights = read_weights(inputs["weights"]) if mixing.weighted else {}
        target = open_data(inputs["target"])
        prior = open_data(inputs["prior"]) if mixing.uses_prior else None
        # Datasets by name, never by path: the stage's outputs hold no cache paths.
        data = TrainDataConfig(
            mode=self.mixing,
            target=target.path or "target",
            retrieved=tuple(f"set:{s}" for s in self.sets),
            modalities=tuple(self.sets),
            prior=(prior.path or "prior") if prior is not None else "",
            weight_values=tuple(weights[s] for s in self.sets) if mixing.weighted else (),
            target_weight=weights.get(TARGET, 0.0),
        )
        run = TrainRunConfig(
            out=str(out),
            profile=self.profile,
            data=data,
            model=self.model,
            optim=self.optim,
            train=self.train,
        )
        # The inputs' stage keys (their folders' names) are the data's content address.
        identity = {name: folder.name for name, folder in sorted(inputs.items())}
        train_final(
            run,
            target,
            [open_dataset(p) for p in sets],
            prior,
            features=frozen_features(inputs),
            identity=identity,
            snapshots=self.snapshots,
        )
