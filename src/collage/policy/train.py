"""Training: the step loop, checkpoints that resume bit-for-bit, and the final-policy run.

`Trainer` owns a model, its optimizer, a `WindowSource` and a `MixtureSampler`; one step
draws a batch, computes loss = NLL(chunk) + l2·||θ||² and takes an Adam step. Its state
(model, optimizer, sampler, and the torch / numpy / python RNG states) round-trips through
`state_dict`, so a run interrupted after a checkpoint and resumed ends with the same
parameters as one that never stopped. `train_final` wires this to datasets on disk: windows,
weighted sampling by mode, resume checkpoints, a JSONL metrics log and the final policy
(a checkpoint folder: collage.policy.checkpoint).
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import random
import sys
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from collage.atomic import atomic_file, check_dir_location, make_dir, save_torch
from collage.data.episode import Dataset
from collage.errors import UserError
from collage.policy import checkpoint as ckpt_format
from collage.policy.checkpoint import is_checkpoint
from collage.policy.config import ModelConfig, OptimConfig, TrainRunConfig, to_dict, warmup_note
from collage.policy.mixing import MIXINGS
from collage.policy.model import TransformerGMMPolicy, l2_penalty
from collage.policy.sampler import MixtureSampler
from collage.policy.windows import (
    Batch,
    FrameStore,
    Normalizer,
    TextEncoder,
    WindowSource,
    build_store,
    encode_instructions,
)

if TYPE_CHECKING:
    from collage.policy.frozen import FeatureIndex, FrozenFeatures, VisualSpec

log = logging.getLogger(__name__)

# Resume checkpoints (checkpoints/step_*.pt): the trainer's whole state, read back only by
# the run that wrote them and with torch's weights-only loader (no code runs).
RESUME_FORMAT = "collage-resume/1"


def lr_at(step: int, total: int, cfg: OptimConfig) -> float:
    """Linear warmup, then cosine decay to min_lr_ratio · lr at the last step."""
    warmup = cfg.warmup_for(total)
    if warmup and step < warmup:
        return cfg.lr * (step + 1) / warmup
    span = max(1, total - warmup)
    progress = min(1.0, (step - warmup) / span)
    cosine = 0.5 * (1 + math.cos(math.pi * progress))
    return cfg.lr * (cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * cosine)


def to_torch(batch: Batch, device: torch.device) -> tuple[Any, ...]:
    """(low_dim, images, text, actions, features or None) as tensors on `device`."""
    return (
        torch.from_numpy(batch.low_dim).to(device),
        {cam: torch.from_numpy(v).to(device) for cam, v in batch.images.items()},
        torch.from_numpy(batch.text).to(device),
        torch.from_numpy(batch.actions).to(device),
        None if batch.features is None else torch.from_numpy(batch.features).to(device),
    )


@dataclass
class PolicySpec:
    """Everything besides the weights needed to rebuild a trained policy."""

    model: ModelConfig
    lowdim_dim: int
    action_dim: int
    norm: Normalizer
    text_encoder: str  # name for `resolve_text_encoder`; "" when a custom callable was used
    instructions: dict[str, list[float]]  # embeddings of the training instructions
    visual: VisualSpec | None = None  # the frozen visual features' encoder, cameras, size

    @property
    def feature_dim(self) -> int:
        return self.visual.dim if self.visual is not None else 0

    @property
    def cameras(self) -> tuple[str, ...]:
        """The cameras the policy reads: the ResNet's, then the frozen visual features'."""
        visual = self.visual.cameras if self.visual is not None else ()
        return tuple(dict.fromkeys((*self.model.cameras, *visual)))

    def to_dict(self) -> dict[str, Any]:
        out = {
            "model": to_dict(self.model),
            "lowdim_dim": self.lowdim_dim,
            "action_dim": self.action_dim,
            "norm": self.norm.to_dict(),
            "text_encoder": self.text_encoder,
            "instructions": self.instructions,
        }
        if self.visual is not None:
            out["visual"] = self.visual.to_dict()
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PolicySpec:
        from collage.policy.frozen import VisualSpec
        from collage.settings import validate

        return cls(
            model=validate(ModelConfig, d["model"], "checkpoint model"),
            lowdim_dim=int(d["lowdim_dim"]),
            action_dim=int(d["action_dim"]),
            norm=Normalizer.from_dict(d["norm"]),
            text_encoder=str(d["text_encoder"]),
            instructions={k: list(v) for k, v in d["instructions"].items()},
            visual=VisualSpec.from_dict(d["visual"]) if d.get("visual") else None,
        )

    def build_model(self) -> TransformerGMMPolicy:
        return TransformerGMMPolicy(self.model, self.lowdim_dim, self.action_dim, self.feature_dim)


class Trainer:
    """One model, its optimizer and its data; `step()` is one gradient step."""

    def __init__(
        self,
        spec: PolicySpec,
        source: WindowSource,
        sampler: MixtureSampler,
        optim: OptimConfig,
        total_steps: int,
        batch_size: int,
        seed: int,
        device: str = "cpu",
    ) -> None:
        # Seed every generator the run touches: init (torch), dropout (torch), any library
        # that uses numpy's or python's global state.
        torch.manual_seed(seed)
        np.random.seed(seed % 2**32)
        random.seed(seed)
        self.device = torch.device(device)
        self.spec = spec
        self.model = spec.build_model().to(self.device)
        self.source = source
        self.sampler = sampler
        self.optim_cfg = optim
        self.total_steps = total_steps
        self.batch_size = batch_size
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=optim.lr)
        self.step_count = 0

    def step(self) -> dict[str, float]:
        self.model.train()
        lr = lr_at(self.step_count, self.total_steps, self.optim_cfg)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        batch = self.source.gather(self.sampler.sample(self.batch_size))
        low, imgs, text, acts, feats = to_torch(batch, self.device)
        nll = -self.model.log_prob(low, imgs, text, acts, feats).sum(-1).mean()
        reg = l2_penalty(self.model) if self.optim_cfg.l2 else torch.zeros((), device=self.device)
        loss = nll + self.optim_cfg.l2 * reg
        if not torch.isfinite(loss):
            # A NaN step would poison every later one; stop before it reaches the weights.
            raise UserError(
                f"training: loss is {loss.item()} at step {self.step_count + 1} (non-finite "
                "data or a diverging run; lower optim.lr); no policy was written"
            )
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.optim_cfg.grad_clip:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.optim_cfg.grad_clip)
        self.optimizer.step()
        self.step_count += 1
        return {"step": self.step_count, "loss": loss.item(), "nll": nll.item(), "lr": lr}

    @torch.no_grad()
    def first_step_log_likelihood(self, source: WindowSource, anchors: np.ndarray) -> np.ndarray:
        """log π(a_t | s_{t-h+1..t}, ℓ) in raw action units for each anchor (eval mode)."""
        return first_step_log_likelihood(self.model, self.spec, source, anchors, self.device)

    def state_dict(self) -> dict[str, Any]:
        return {
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "sampler": self.sampler.state_dict(),
            "step": self.step_count,
            "torch_rng": torch.get_rng_state(),
            "cuda_rng": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
            "numpy_rng": _numpy_state_plain(np.random.get_state(legacy=False)),
            "python_rng": random.getstate(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.sampler.load_state_dict(state["sampler"])
        self.step_count = int(state["step"])
        torch.set_rng_state(state["torch_rng"])
        if state["cuda_rng"] and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(state["cuda_rng"])
        np.random.set_state(_numpy_state_array(state["numpy_rng"]))
        random.setstate(state["python_rng"])


@torch.no_grad()
def first_step_log_likelihood(
    model: TransformerGMMPolicy,
    spec: PolicySpec,
    source: WindowSource,
    anchors: np.ndarray,
    device: torch.device,
    batch_size: int = 256,
) -> np.ndarray:
    """Per-anchor log-likelihood of the first chunk action, converted to raw action units.

    Windows in `source` are normalised with `source`'s normaliser, which must be `spec.norm`
    (the reference policy's), so scores of different policies are comparable once the
    Jacobian of that normalisation is added.
    """
    was_training = model.training
    model.eval()
    out = []
    for i in range(0, len(anchors), batch_size):
        low, imgs, text, acts, feats = to_torch(source.gather(anchors[i : i + batch_size]), device)
        out.append(model.log_prob(low, imgs, text, acts, feats)[:, 0].cpu().numpy())
    model.train(was_training)
    ll = np.concatenate(out) if out else np.zeros(0)
    return ll.astype(np.float64) + spec.norm.act_log_det()


def make_source(
    store: FrameStore,
    norm: Normalizer,
    embeddings: np.ndarray,
    cfg: ModelConfig,
) -> WindowSource:
    return WindowSource(store, norm, embeddings, cfg.frame_stack, cfg.action_chunk)


def make_spec(
    cfg: ModelConfig,
    store: FrameStore,
    embeddings: np.ndarray,
    text_encoder_name: str,
    norm: Normalizer | None = None,
    visual: VisualSpec | None = None,
) -> PolicySpec:
    if bool(cfg.visual_features) != (store.features is not None) or (
        store.features is not None and (visual is None or visual.dim != store.features.shape[1])
    ):
        raise ValueError("model.visual_features needs the store's features and their VisualSpec")
    return PolicySpec(
        model=cfg,
        lowdim_dim=int(store.low_dim.shape[1]),
        action_dim=int(store.actions.shape[1]),
        norm=norm or Normalizer.fit(store.low_dim, store.actions, store.features),
        text_encoder=text_encoder_name,
        instructions={t: embeddings[i].tolist() for i, t in enumerate(store.instructions)},
        visual=visual,
    )


# --------------------------------------------------------------------------- final run


@dataclass
class TrainingData:
    """The datasets of a run in store order, and the sampler groups built over them."""

    store: FrameStore
    groups: list[np.ndarray]
    weights: list[float]
    group_names: list[str]
    visual: VisualSpec | None = None


def modality_names(paths: Sequence[str], names: Sequence[str]) -> list[str]:
    out = list(names) if names else [Path(p).name.split(".")[0] or Path(p).name for p in paths]
    if len(set(out)) != len(out):
        raise UserError(f"data.modalities: names must be distinct, got {out}; set data.modalities")
    return out


def load_weights_file(path: str, names: Sequence[str]) -> list[float]:
    """Weights per modality name from a `collage weigh` JSON file."""
    p = Path(path)
    try:
        doc = json.loads(p.read_text())
        weights = doc["weights"]
    except FileNotFoundError as err:
        raise UserError(f"{path}: no such weights file") from err
    except (json.JSONDecodeError, KeyError, TypeError) as err:
        raise UserError(f"{path}: not a weights file from `collage weigh` ({err})") from err
    missing = [n for n in names if n not in weights]
    if missing:
        raise UserError(f"{path}: no weight for modality(ies) {missing}; has {sorted(weights)}")
    return [float(weights[n]) for n in names]


def assemble(
    run: TrainRunConfig,
    target: Dataset,
    retrieved: Sequence[Dataset],
    prior: Dataset | None,
    *,
    progress: bool = True,
    features: FeatureIndex | None = None,
) -> TrainingData:
    """Load the run's datasets into one store and build the sampler groups of its mode.

    With `features` (model.visual_features), every frame's frozen vector is loaded too.
    """
    d, m = run.data, run.model
    mixing = MIXINGS[d.mode]
    if mixing.uses_prior and prior is None:
        raise UserError(f"data.prior: mode {d.mode!r} needs the prior dataset")
    datasets = mixing.datasets(target, retrieved, prior)
    names: list[str] = []
    weights: list[float] = []
    if mixing.weighted:  # read the weights first: a bad file fails before pixels load
        names = modality_names(d.retrieved, d.modalities)
        weights = list(d.weight_values) if d.weight_values else load_weights_file(d.weights, names)
        if len(retrieved) != len(names):
            raise ValueError("one dataset per data.retrieved entry is required")
    store = build_store(
        datasets, m.obs_keys, m.cameras, m.image_size, progress=progress, features=features
    )
    visual = features.spec() if features is not None else None
    specs = mixing.groups(list(zip(names, weights, strict=True)), d.target_weight, len(datasets))
    return TrainingData(
        store,
        [store.frames_of_sources(list(src)) for _, _, src in specs],
        [w for _, w, _ in specs],
        [n for n, _, _ in specs],
        visual,
    )


def config_digest(
    run: TrainRunConfig,
    features: Mapping[str, Any] | None = None,
    data: Mapping[str, str] | None = None,
) -> str:
    """Hash of what determines a run's result (not device, threads, logging or checkpoints).

    `features`: the frozen features' identity (encoder id and dataset fingerprint per
    store), in place of the store folders' paths. `data`: the datasets' identity (content
    fingerprints, or a stage's input keys) in place of their paths, so the same data in
    another folder gives the same digest.
    """
    d = to_dict(run)
    d.pop("out", None)
    if data is not None:
        for k in ("target", "retrieved", "prior", "weights"):
            d["data"].pop(k, None)
        d["data_identity"] = dict(data)
    for k in ("device", "num_threads", "checkpoint_every", "keep_checkpoints", "log_every"):
        d["train"].pop(k, None)
    for k in ("target_features", "prior_features"):
        d["data"].pop(k, None)
    if not run.model.visual_features:  # digests of runs without them stay as they were
        for k in ("visual_features", "visual_options", "visual_cameras"):
            d["model"].pop(k, None)
    if features:
        d["features"] = dict(features)
    return hashlib.blake2b(json.dumps(d, sort_keys=True).encode(), digest_size=12).hexdigest()


def run_features(run: TrainRunConfig, features: FrozenFeatures | None) -> FrozenFeatures | None:
    """The run's frozen features: `features`, else data.target_features / prior_features.

    A model with visual_features needs them; a model without refuses them.
    """
    from collage.policy.frozen import FrozenFeatures

    d = run.data
    if features is None and (d.target_features or d.prior_features):
        features = FrozenFeatures(target=d.target_features, prior=d.prior_features)
    if run.model.visual_features and features is None:
        raise UserError(
            f"model.visual_features = {run.model.visual_features!r} reads vectors from the "
            "embedding store: set data.target_features and data.prior_features (the store "
            "folders of the target and the prior)"
        )
    if features is not None and not run.model.visual_features:
        raise UserError(
            "data.target_features / prior_features: set only with model.visual_features"
        )
    return features


def _save_torch(obj: Any, path: Path, overwrite: bool = True) -> None:
    save_torch(obj, path, overwrite=overwrite)  # in memory first: no temp name in the zip


def _numpy_state_plain(state: dict[str, Any]) -> dict[str, Any]:
    """numpy's legacy RNG state with its key array as a list (weights-only loadable)."""
    inner = dict(state["state"])
    inner["key"] = [int(v) for v in inner["key"]]
    return {**state, "state": inner}


def _numpy_state_array(state: dict[str, Any]) -> dict[str, Any]:
    inner = dict(state["state"])
    inner["key"] = np.asarray(inner["key"], np.uint32)
    return {**state, "state": inner}


def load_resume_state(path: Path, device: str | torch.device = "cpu") -> dict[str, Any]:
    """A resume checkpoint, with torch's weights-only unpickler (tensors and plain data)."""
    try:
        state = torch.load(path, map_location=device, weights_only=True)
    except Exception as err:
        raise UserError(
            f"{path}: not a readable resume checkpoint (torch.load failed with "
            f"{type(err).__name__}); delete it to restart from the one before"
        ) from None
    if not isinstance(state, dict) or state.get("format") != RESUME_FORMAT:
        raise UserError(f"{path}: not a {RESUME_FORMAT} checkpoint")
    return state


def snapshot_path(out: Path, step: int) -> Path:
    """The checkpoint folder where `train_final` keeps the model at `step` (a learning
    curve's point)."""
    return out / "snapshots" / f"step_{step:08d}"


def data_identity(
    target: Dataset, retrieved: Sequence[Dataset], prior: Dataset | None
) -> dict[str, str]:
    """The training data's content fingerprints, by role."""
    out = {"target": target.fingerprint}
    out |= {f"retrieved:{i}": ds.fingerprint for i, ds in enumerate(retrieved)}
    if prior is not None:
        out["prior"] = prior.fingerprint
    return out


def _checkpoints(out: Path) -> list[Path]:
    return sorted((out / "checkpoints").glob("step_*.pt"))


def train_final(
    run: TrainRunConfig,
    target: Dataset,
    retrieved: Sequence[Dataset] = (),
    prior: Dataset | None = None,
    *,
    text_encoder: TextEncoder | None = None,
    text_encoder_name: str = "language",
    resume: bool = True,
    progress: bool = True,
    on_step: Callable[[dict[str, float]], None] | None = None,
    features: FrozenFeatures | None = None,
    identity: Mapping[str, str] | None = None,
    snapshots: Sequence[int] = (),
) -> Path:
    """Train the final policy into `run.out` (a checkpoint folder once complete:
    collage.policy.checkpoint); returns that folder.

    `identity` names the datasets' content for the resume check (default: their
    fingerprints) and is recorded in the checkpoint's interface; `snapshots`: steps before
    the last at which the model is also kept, as checkpoint folders
    `snapshots/step_<N>/`, for learning curves.

    An existing output folder with checkpoints of the same configuration is resumed from
    its latest checkpoint (unless `resume` is False, which refuses it instead). A model
    with `visual_features` reads its vectors from `features` (else from the run's
    data.target_features / prior_features).
    """
    out = _output_folder(run)
    if bad := sorted(s for s in set(snapshots) if not 0 < s < run.train.steps):
        raise UserError(
            f"snapshots: step {bad[0]} is not between 0 and train.steps = "
            f"{run.train.steps} (the last step is the final policy itself)"
        )
    features = run_features(run, features)
    if identity is None:
        identity = data_identity(target, retrieved, prior)
    digest = config_digest(run, features.identity() if features is not None else None, identity)
    existing = _checkpoints(out) if out.exists() else []
    ours = {"config.json", "metrics.jsonl", "checkpoints", "snapshots", ckpt_format.WEIGHTS_FILE}
    if out.exists() and not existing and any(p.name not in ours for p in out.iterdir()):
        raise UserError(f"{out}: exists and is not a training run folder; choose another --out")
    if existing and not resume:
        raise UserError(f"{out}: holds checkpoints of an earlier run; resume it or use a new --out")
    if run.train.num_threads:
        torch.set_num_threads(run.train.num_threads)
    if run.train.device.startswith("cuda") and not torch.cuda.is_available():
        raise UserError(f"train.device: {run.train.device!r} requested but CUDA is not available")
    if note := warmup_note(run.optim, run.train.steps):
        log.warning("%s", note)

    data, trainer = _trainer(
        run, target, retrieved, prior, features, text_encoder, text_encoder_name, progress
    )
    interface = describe_interface(trainer.spec, target, data.store.instructions, identity)
    make_dir(out)
    if existing:
        _resume(out, trainer, existing[-1], digest)
    else:
        # No absolute paths: the folder may be an attempt that is renamed when committed.
        recorded = {k: v for k, v in to_dict(run).items() if k != "out"}
        with atomic_file(out / "config.json", overwrite=True) as tmp:
            tmp.write_text(
                json.dumps(
                    {
                        **recorded,
                        "groups": data.group_names,
                        "weights": data.weights,
                        "features": features.identity() if features else None,
                    },
                    indent=2,
                )
            )
        (out / "metrics.jsonl").write_text("")  # stopped before its first checkpoint: anew
    _loop(trainer, run, out, digest, interface, set(snapshots), progress, on_step)
    _save_policy(trainer, digest, interface, out)
    log.info("wrote the policy into %s", out)
    return out


def _output_folder(run: TrainRunConfig) -> Path:
    """`run.out`, checked: a folder (or nothing yet) in a writable place, not complete."""
    if not run.out:
        raise UserError("out: missing (the output folder of the run)")
    out = Path(run.out)
    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: is a file, expected the run's output folder (--out)")
    check_dir_location(out)
    if is_checkpoint(out):
        raise UserError(
            f"{out}: a finished policy already exists there (the run is "
            "complete; choose another --out)"
        )
    return out


def _trainer(
    run: TrainRunConfig,
    target: Dataset,
    retrieved: Sequence[Dataset],
    prior: Dataset | None,
    features: FrozenFeatures | None,
    text_encoder: TextEncoder | None,
    text_encoder_name: str,
    progress: bool,
) -> tuple[TrainingData, Trainer]:
    """The run's data in one store, its policy spec and a Trainer at step 0."""
    from collage.policy.text import resolve_text_encoder

    index = features.open(run.model) if features is not None else None
    data = assemble(run, target, retrieved, prior, progress=progress, features=index)
    encoder = text_encoder or resolve_text_encoder(text_encoder_name)
    emb = encode_instructions(data.store.instructions, encoder, run.model.text_dim)
    spec = make_spec(run.model, data.store, emb, text_encoder_name, visual=data.visual)
    source = make_source(data.store, spec.norm, emb, run.model)
    sampler = MixtureSampler(data.groups, data.weights, seed=run.train.seed)
    return data, Trainer(
        spec,
        source,
        sampler,
        run.optim,
        run.train.steps,
        run.train.batch_size,
        run.train.seed,
        run.train.device,
    )


def _resume(out: Path, trainer: Trainer, checkpoint: Path, digest: str) -> None:
    """Load the latest checkpoint of the same configuration; trim the metrics log to it."""
    state = load_resume_state(checkpoint, trainer.device)
    if state.get("config_digest") != digest:
        raise UserError(
            f"{out}: its checkpoints come from a different configuration; use a new --out"
        )
    trainer.load_state_dict(state["trainer"])
    log.info("resumed %s at step %d", out, trainer.step_count)
    # Drop metrics logged after the checkpoint so the log matches an unbroken run.
    metrics = out / "metrics.jsonl"
    kept = []
    if metrics.exists():
        kept = [
            line
            for line in metrics.read_text().splitlines()
            if line.strip() and json.loads(line)["step"] <= trainer.step_count
        ]
    with atomic_file(metrics, overwrite=True) as tmp:
        tmp.write_text("".join(line + "\n" for line in kept))


def describe_interface(
    spec: PolicySpec, target: Dataset, instructions: Sequence[str], identity: Mapping[str, str]
) -> dict[str, Any]:
    """The robot-facing interface recorded in the policy's checkpoints."""
    from collage.policy.interface import describe

    m = spec.model
    return describe(
        m.obs_keys,
        spec.cameras,
        target,
        action_chunk=m.action_chunk,
        frame_stack=m.frame_stack,
        instructions=instructions,
        training_data=identity,
    )


def _save_policy(trainer: Trainer, digest: str, interface: Mapping[str, Any], folder: Path) -> None:
    ckpt_format.save_checkpoint(
        folder,
        trainer.spec.to_dict(),
        trainer.model.state_dict(),
        step=trainer.step_count,
        config_digest=digest,
        interface=interface,
    )


def _resume_file(trainer: Trainer, digest: str) -> dict[str, Any]:
    """A resume checkpoint: the trainer's whole state, its step and configuration digest."""
    return _canonical(
        {
            "format": RESUME_FORMAT,
            "step": trainer.step_count,
            "config_digest": digest,
            "trainer": trainer.state_dict(),
        }
    )


def _canonical(obj: Any) -> Any:
    """`obj` rebuilt so its pickle depends on its values only, not on its history.

    pickle writes an object seen before as a reference to the first copy (its memo), by
    identity: a resumed run's optimizer keys ("step", ...) are strings read back from the
    checkpoint, not the literals an unbroken run shares, so the same state gave other
    bytes. Here equal strings are one object (interned) and containers are fresh, never
    shared; tensors are kept as they are (torch stores each storage once, by value order).
    """
    if type(obj) is str:
        return sys.intern(obj)
    if isinstance(obj, OrderedDict):  # a module's state_dict: keep its version metadata
        out: OrderedDict[Any, Any] = OrderedDict(
            (_canonical(k), _canonical(v)) for k, v in obj.items()
        )
        if (meta := getattr(obj, "_metadata", None)) is not None:
            out._metadata = _canonical(meta)  # type: ignore[attr-defined]
        return out
    if type(obj) is dict:
        return {_canonical(k): _canonical(v) for k, v in obj.items()}
    if type(obj) in (list, tuple):
        return type(obj)(_canonical(v) for v in obj)
    return obj


def _loop(
    trainer: Trainer,
    run: TrainRunConfig,
    out: Path,
    digest: str,
    interface: Mapping[str, Any],
    snapshots: set[int],
    progress: bool,
    on_step: Callable[[dict[str, float]], None] | None,
) -> None:
    """Steps to train.steps: the metrics log, snapshots, rotating resume checkpoints."""
    from collage.progress import bar as progress_bar

    cfg = run.train
    bar = progress_bar(
        total=cfg.steps,
        initial=trainer.step_count,
        desc="training",
        unit="step",
        disable=not progress,
    )
    with (out / "metrics.jsonl").open("a") as log_file:
        while trainer.step_count < cfg.steps:
            m = trainer.step()
            bar.update(1)
            step = trainer.step_count
            if step % cfg.log_every == 0 or step == cfg.steps:
                log_file.write(json.dumps(m) + "\n")
                log_file.flush()
                bar.set_postfix(loss=f"{m['loss']:.3f}", nll=f"{m['nll']:.3f}")
            if step in snapshots:
                _save_policy(trainer, digest, interface, snapshot_path(out, step))
            if step % cfg.checkpoint_every == 0 and step < cfg.steps:
                _save_torch(
                    _resume_file(trainer, digest), out / "checkpoints" / f"step_{step:08d}.pt"
                )
                for old in _checkpoints(out)[: -cfg.keep_checkpoints]:
                    old.unlink()
            if on_step is not None:
                on_step(m)
    bar.close()
