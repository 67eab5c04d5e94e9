"""Modality weights from reference policies (paper §3.2, appendix "Weight Estimation").

For each modality f a reference policy trains on D_retrieved^f alone. At the scoring epochs
(60, 70, 80, 90, 100 of 100, scaled to the configured epoch count) it scores the target
demonstrations: S_f^(e) = reduction over target pairs of log π(a_t | s_{t-h+1..t}, ℓ), in
raw action units (the normalisation's Jacobian is added, so policies with different action
statistics are comparable). S_f is the mean over those epochs and w = softmax(S / T).

Why "mean" is the default reduction: the paper writes S_f as a sum over target pairs, but
with a few hundred pairs a sum makes softmax(S / 2) one-hot, while the paper reports soft
weights at T = 2 (e.g. 0.28 / 0.18 / 0.46 / 0.07); those need per-pair scale. "sum" is kept
for the formula as written.

The k reference trainings are independent; they run in parallel processes, each with
`threads_per_worker` torch threads and the same seed (so modalities differ only by data),
on the torch device given (`device`; the run's reference stages pass [run].device).
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from collage.atomic import atomic_files, dumps_json
from collage.data.episode import Dataset
from collage.errors import UserError
from collage.policy.config import (
    ModelConfig,
    OptimConfig,
    ReferenceConfig,
    to_dict,
    warmup_note,
)
from collage.policy.windows import FrameStore, TextEncoder, build_store, encode_instructions
from collage.progress import bar as progress_bar
from collage.progress import report
from collage.settings import keyed_fields, plain

if TYPE_CHECKING:
    from collage.policy.frozen import FrozenFeatures, VisualSpec

log = logging.getLogger(__name__)


def softmax_weights(scores: Sequence[float], temperature: float) -> np.ndarray:
    """w_f = exp(S_f / T) / Σ exp(S_f' / T), computed stably."""
    s = np.asarray(scores, dtype=np.float64) / temperature
    s -= s.max()
    e = np.exp(s)
    return e / e.sum()


SPREAD_LARGEST = 0.6  # the largest weight `temperature_for` aims at: one set ahead, not alone


def temperature_for(scores: Sequence[float], largest: float = SPREAD_LARGEST) -> float | None:
    """The T at which softmax(S / T)'s largest weight is `largest` (between 1/k and 1):
    the largest weight falls monotonically from 1 to 1/k as T grows, so bisect on log T.
    None when no T gives it (fewer than 2 scores, all equal, or best ones tied)."""
    s = np.asarray(scores, dtype=np.float64)
    if s.size < 2 or not 1 / s.size < largest < 1:
        return None
    top = s == s.max()
    if top.all() or 1 / top.sum() <= largest:  # tied best sets share the weight at any T
        return None
    gap, spread = float(s.max() - s[~top].max()), float(s.max() - s.min())
    lo, hi = np.log(gap) - 8, np.log(spread) + 12  # w_max ≈ 1 / ties at lo, ≈ 1/k at hi
    for _ in range(80):
        mid = (lo + hi) / 2
        if softmax_weights(s, float(np.exp(mid))).max() > largest:
            lo = mid
        else:
            hi = mid
    return float(np.exp((lo + hi) / 2))


@dataclass
class ReferenceJob:
    """Everything one reference training needs, picklable for a worker process."""

    modality: str
    retrieved: FrameStore
    retrieved_text: np.ndarray
    target: FrameStore
    target_text: np.ndarray
    model: ModelConfig
    optim: OptimConfig
    reference: ReferenceConfig
    visual: VisualSpec | None = None
    device: str = "cpu"  # where the policy trains and scores ("cpu" or "cuda[:N]")


@dataclass
class ReferenceResult:
    """Scores of one modality's reference policy."""

    modality: str
    epoch_scores: dict[int, float]
    score: float
    n_pairs: int
    n_windows: int
    steps_per_epoch: int
    seconds: float


def run_reference(job: ReferenceJob) -> ReferenceResult:
    """Train one reference policy on its retrieved set; score the target at the epochs."""
    import torch

    from collage.devices import require_device
    from collage.policy.sampler import MixtureSampler
    from collage.policy.train import Trainer, make_source, make_spec

    ref = job.reference
    require_device(job.device, "reference policy: device")
    torch.set_num_threads(ref.threads_per_worker)
    t0 = time.perf_counter()
    spec = make_spec(
        job.model, job.retrieved, job.retrieved_text, text_encoder_name="", visual=job.visual
    )
    source = make_source(job.retrieved, spec.norm, job.retrieved_text, job.model)
    target_source = make_source(job.target, spec.norm, job.target_text, job.model)
    windows = job.retrieved.frames_of_sources([0])
    target_anchors = job.target.frames_of_sources([0])
    steps_per_epoch = max(1, -(-len(windows) // ref.batch_size))
    score_epochs = set(ref.scaled_score_epochs())
    sampler = MixtureSampler([windows], [1.0], seed=ref.seed)
    total = ref.epochs * steps_per_epoch
    if note := warmup_note(job.optim, total, f"the {job.modality} reference policy"):
        log.warning("%s", note)
    trainer = Trainer(
        spec, source, sampler, job.optim, total, ref.batch_size, ref.seed, device=job.device
    )
    scores: dict[int, float] = {}
    for epoch in range(1, ref.epochs + 1):
        for _ in range(steps_per_epoch):
            trainer.step()
        report(epoch, ref.epochs, "epoch", f"reference {job.modality}")  # (in a stage)
        if epoch in score_epochs:
            ll = trainer.first_step_log_likelihood(target_source, target_anchors)
            scores[epoch] = float(ll.mean() if ref.reduction == "mean" else ll.sum())
            log.info("%s epoch %d: S = %.4f", job.modality, epoch, scores[epoch])
    return ReferenceResult(
        modality=job.modality,
        epoch_scores=scores,
        score=float(np.mean(list(scores.values()))),
        n_pairs=len(target_anchors),
        n_windows=len(windows),
        steps_per_epoch=steps_per_epoch,
        seconds=time.perf_counter() - t0,
    )


@dataclass
class WeightsResult:
    """The weights and the evidence behind them (written as JSON by `write_weights`)."""

    modalities: list[str]
    weights: list[float]
    references: list[ReferenceResult]
    temperature: float
    reduction: str
    config: dict[str, Any]
    score_scale: str = "sum"  # "per-dimension": the softmax read S / action_dim
    action_dim: int = 0  # the target's action width (recorded where S was divided by it)

    def to_json(self) -> dict[str, Any]:
        # the paper's weights files stay byte-identical: the scale only where it is not "sum"
        scaled = (
            {"score_scale": self.score_scale, "action_dim": self.action_dim}
            if self.score_scale != "sum"
            else {}
        )
        return {
            "weights": dict(zip(self.modalities, self.weights, strict=True)),
            "scores": {r.modality: r.score for r in self.references},
            "temperature": self.temperature,
            "reduction": self.reduction,
            **scaled,
            "per_checkpoint": {
                r.modality: {str(e): s for e, s in sorted(r.epoch_scores.items())}
                for r in self.references
            },
            # Wall-clock seconds are not results: they live in `timings_json` (a separate
            # file), so the same inputs give the same weights file, byte for byte.
            "references": [
                {k: v for k, v in asdict(r).items() if k not in ("epoch_scores", "seconds")}
                for r in self.references
            ],
            "config": self.config,
        }

    def timings_json(self) -> dict[str, Any]:
        return {"seconds": {r.modality: r.seconds for r in self.references}}


def prepare_reference(
    modality: str,
    retrieved: Dataset,
    target: Dataset,
    model: ModelConfig,
    reference: ReferenceConfig,
    text_encoder: TextEncoder,
    optim: OptimConfig | None = None,
    *,
    progress: bool = False,
    features: FrozenFeatures | None = None,
    device: str = "cpu",
) -> ReferenceJob:
    """One reference training's inputs: the set's and the target's windows and texts; the
    policy trains on `device`.

    A model with `visual_features` reads frozen vectors from `features` (the target's and
    the prior's embedding stores; retrieved windows are looked up in the prior's)."""
    index = features.open(model) if features is not None else None
    target_store = build_store(
        [target], model.obs_keys, model.cameras, model.image_size, progress=progress, features=index
    )
    store = build_store(
        [retrieved],
        model.obs_keys,
        model.cameras,
        model.image_size,
        progress=progress,
        features=index,
    )
    for what, a, b in (
        ("actions", store.actions, target_store.actions),
        ("low-dim observations", store.low_dim, target_store.low_dim),
    ):
        if a.shape[1] != b.shape[1]:
            raise UserError(
                f"{retrieved.path or modality}: {a.shape[1]}-d {what}, the target has {b.shape[1]}"
            )
    texts = sorted({*target_store.instructions, *store.instructions})
    emb = encode_instructions(texts, text_encoder, model.text_dim)
    row = {t: i for i, t in enumerate(texts)}

    def text_of(st: FrameStore) -> np.ndarray:
        return emb[[row[t] for t in st.instructions]]

    return ReferenceJob(
        modality,
        store,
        text_of(store),
        target_store,
        text_of(target_store),
        model,
        optim or OptimConfig(),
        reference,
        index.spec() if index is not None else None,
        device,
    )


TARGET = "target"  # the candidate "D_target alone" (leave-one-out scored)


def prepare_target_folds(
    target: Dataset,
    model: ModelConfig,
    reference: ReferenceConfig,
    text_encoder: TextEncoder,
    optim: OptimConfig | None = None,
    *,
    features: FrozenFeatures | None = None,
    device: str = "cpu",
) -> list[ReferenceJob]:
    """Leave-one-out jobs for the candidate D_target: fold i trains a reference policy on
    every target demonstration but i and scores demonstration i, so the candidate is never
    scored on its own training data (as the retrieved sets are not)."""
    if len(target) < 2:
        raise UserError(
            f"{target.path or 'target'}: the D_target candidate needs at least 2 "
            "target demonstrations (leave-one-out)"
        )
    index = features.open(model) if features is not None else None
    store = build_store(
        [target], model.obs_keys, model.cameras, model.image_size, progress=False, features=index
    )
    text = encode_instructions(store.instructions, text_encoder, model.text_dim)
    visual = index.spec() if index is not None else None
    n = len(store.ep_start)
    return [
        ReferenceJob(
            TARGET,
            store.select([j for j in range(n) if j != i]),
            text,
            store.select([i]),
            text,
            model,
            optim or OptimConfig(),
            reference,
            visual,
            device,
        )
        for i in range(n)
    ]


def pool_folds(folds: Sequence[ReferenceResult], reduction: str) -> ReferenceResult:
    """One candidate's score from its leave-one-out folds: per scoring epoch, the mean over
    every held-out pair ("mean") or the sum over all of them ("sum")."""
    epochs = sorted(folds[0].epoch_scores)
    pairs = sum(f.n_pairs for f in folds)

    def pooled(e: int) -> float:
        if reduction == "sum":
            return float(sum(f.epoch_scores[e] for f in folds))
        return float(sum(f.epoch_scores[e] * f.n_pairs for f in folds) / pairs)

    scores = {e: pooled(e) for e in epochs}
    return ReferenceResult(
        modality=folds[0].modality,
        epoch_scores=scores,
        score=float(np.mean(list(scores.values()))),
        n_pairs=pairs,
        n_windows=sum(f.n_windows for f in folds),
        steps_per_epoch=max(f.steps_per_epoch for f in folds),
        seconds=sum(f.seconds for f in folds),
    )


def combine(
    references: Sequence[ReferenceResult],
    model: ModelConfig,
    reference: ReferenceConfig,
    optim: OptimConfig | None = None,
    *,
    features: FrozenFeatures | None = None,
    action_dim: int = 0,
) -> WeightsResult:
    """w = softmax(S / T) over the reference policies' scores, in their order; with
    `reference.score_scale` "per-dimension", over S / `action_dim` (the target's action
    width, which every score is summed over)."""
    bad = [r for r in references if not np.isfinite(r.score)]
    if bad:
        raise UserError(
            f"weigh: the reference policy of {', '.join(r.modality for r in bad)} scored "
            f"{', '.join(str(r.score) for r in bad)} on the target (a non-finite "
            "log-likelihood); check the data for NaN/inf and the reference settings"
        )
    scale = 1.0
    if reference.score_scale == "per-dimension":
        if action_dim < 1:
            raise ValueError("combine: per-dimension scores need the target's action width")
        scale = 1.0 / action_dim
    weights = softmax_weights([scale * r.score for r in references], reference.temperature)
    return WeightsResult(
        modalities=[r.modality for r in references],
        weights=[float(w) for w in weights],
        references=list(references),
        temperature=reference.temperature,
        reduction=reference.reduction,
        score_scale=reference.score_scale,
        action_dim=action_dim,
        config={
            "model": to_dict(model),
            "optim": to_dict(optim or OptimConfig()),
            # a new option at its default leaves the file as it was (its stage key too)
            "reference": plain(keyed_fields(reference)),
            **({"features": features.identity()} if features is not None else {}),
        },
    )


def estimate_weights(
    retrieved: Mapping[str, Dataset],
    target: Dataset,
    model: ModelConfig,
    reference: ReferenceConfig,
    text_encoder: TextEncoder,
    optim: OptimConfig | None = None,
    *,
    progress: bool = True,
    features: FrozenFeatures | None = None,
    device: str = "cpu",
) -> WeightsResult:
    """Train one reference policy per retrieved set (on `device`) and turn their scores
    into weights.

    A model with `visual_features` needs `features`: the target's and the prior's
    embedding-store folders (retrieved windows are looked up in the prior's).
    """
    if not retrieved:
        raise UserError("retrieved: at least one retrieved set is needed")
    if model.visual_features and features is None:
        raise UserError(
            f"model.visual_features = {model.visual_features!r}: the reference policies need "
            "the target's and the prior's embedding-store folders (features)"
        )
    names = list(retrieved)
    jobs = [
        prepare_reference(
            n,
            retrieved[n],
            target,
            model,
            reference,
            text_encoder,
            optim,
            progress=progress,
            features=features,
            device=device,
        )
        for n in names
    ]
    workers = reference.workers or min(len(jobs), os.cpu_count() or 1)
    results: dict[str, ReferenceResult] = {}
    bar = progress_bar(
        total=len(jobs), desc="reference policies", unit="policy", disable=not progress
    )
    if workers <= 1 or len(jobs) == 1:
        import torch

        threads = torch.get_num_threads()
        try:
            for job in jobs:
                results[job.modality] = run_reference(job)
                bar.update(1)
        finally:
            torch.set_num_threads(threads)
    else:
        import multiprocessing as mp

        # spawn: workers must not inherit the parent's torch thread pools or locks.
        with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
            futures = [pool.submit(run_reference, job) for job in jobs]
            for fut in as_completed(futures):
                res = fut.result()
                results[res.modality] = res
                bar.update(1)
    bar.close()
    width = int(target[0].actions.shape[1]) if len(target) else 0
    return combine(
        [results[n] for n in names], model, reference, optim, features=features, action_dim=width
    )


def timings_path(path: str | Path) -> Path:
    """Where `write_weights` puts the wall-clock timings: `weights.json` ->
    `weights.timings.json`."""
    p = Path(path)
    return p.with_name(f"{p.stem}.timings.json")


def write_weights(result: WeightsResult, path: str | Path, *, overwrite: bool = False) -> None:
    """Write the weights JSON and, beside it, the timings JSON (`timings_path`), together
    and atomically (refusing to replace existing files, and NaN/inf, which JSON lacks)."""
    weights = dumps_json(result.to_json(), what=str(path), indent=2) + "\n"
    timings = dumps_json(result.timings_json(), what=str(timings_path(path)), indent=2) + "\n"
    # The weights file last: whoever finds it finds its timings too.
    with atomic_files([timings_path(path), path], overwrite=overwrite) as (t_tmp, w_tmp):
        t_tmp.write_text(timings)
        w_tmp.write_text(weights)
