"""Typed configurations for the policy, its training and the reference policies.

Every config is a frozen dataclass built from a TOML table by `from_mapping`, which
rejects unknown keys and values of the wrong type with a `UserError` naming the key, so
a typo fails before any work starts.
"""

from __future__ import annotations

import dataclasses
import json
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, TypeVar

from collage.errors import UserError
from collage.typecheck import check_value

T = TypeVar("T")


@dataclass(frozen=True)
class ModelConfig:
    """The transformer-GMM policy.

    Paper-size defaults follow STRAP's robomimic BC-Transformer-GMM setup (embedding 256,
    4 heads, 8 layers, context 5, 5 modes). `profile("cpu")` is a smaller model for this
    kind of machine. `obs_keys` names low-dimensional observations ("ee_pos" is the
    episode's end-effector position, other names come from `Episode.low_dim`); `cameras`
    names RGB cameras, each read by its own ResNet-18 (GroupNorm, spatial softmax).

    `visual_features` names a visual encoder of `collage.features` (e.g.
    "efficientnet-lite0"); the observation token then also reads that encoder's frozen
    per-frame vector (from the embedding store in training, embedded live in rollouts)
    through a small MLP, instead of a ResNet on pixels. `visual_options` are the encoder's
    options (as `collage embed --set`) and `visual_cameras` the cameras it reads (empty:
    the cameras the embedding store used); several cameras' vectors are averaged, as the
    store does.
    """

    obs_keys: tuple[str, ...] = ("state",)
    cameras: tuple[str, ...] = ()
    image_size: int = 0  # square resize of camera frames; 0 keeps the data's resolution
    frame_stack: int = 5  # h observations of context (s_{t-h+1..t})
    action_chunk: int = 5  # h actions predicted (a_{t..t+h-1})
    embed_dim: int = 256
    num_heads: int = 4
    num_layers: int = 8
    dropout: float = 0.1
    gmm_modes: int = 5
    min_std: float = 1e-4  # robomimic's GMM min_std
    lowdim_hidden: int = 256
    resnet_width: int = 64  # channels of ResNet-18's first stage (64 = the standard net)
    spatial_keypoints: int = 32
    image_feature_dim: int = 64
    text_dim: int = 384  # width of the instruction embedding (MiniLM)
    visual_features: str = ""  # a visual encoder's registry name; "" = off
    visual_options: Mapping[str, Any] = field(default_factory=dict)
    visual_cameras: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        positive = (
            "frame_stack", "action_chunk", "embed_dim", "num_heads", "num_layers",
            "gmm_modes", "lowdim_hidden", "resnet_width", "spatial_keypoints",
            "image_feature_dim", "text_dim",
        )
        for name in positive:
            if getattr(self, name) <= 0:
                raise UserError(f"model.{name}: must be positive, got {getattr(self, name)}")
        if self.embed_dim % self.num_heads:
            raise UserError(
                f"model.embed_dim: {self.embed_dim} is not divisible by num_heads "
                f"{self.num_heads}"
            )
        if not 0.0 <= self.dropout < 1.0:
            raise UserError(f"model.dropout: must be in [0, 1), got {self.dropout}")
        if self.min_std <= 0:
            raise UserError(f"model.min_std: must be positive, got {self.min_std}")
        if self.image_size < 0:
            raise UserError(f"model.image_size: must be >= 0, got {self.image_size}")
        if self.resnet_width % 16:
            raise UserError(
                f"model.resnet_width: must be a multiple of 16 (GroupNorm groups), "
                f"got {self.resnet_width}"
            )
        if not self.obs_keys and not self.cameras and not self.visual_features:
            raise UserError("model: needs at least one of obs_keys, cameras or visual_features")
        self._check_visual()

    def _check_visual(self) -> None:
        if not self.visual_features:
            for name in ("visual_options", "visual_cameras"):
                if getattr(self, name):
                    raise UserError(f"model.{name}: set only with model.visual_features")
            return
        from collage.features.registry import ENCODERS

        visual = sorted(n for m, n in ENCODERS if m == "visual")
        cls = ENCODERS.get(("visual", self.visual_features))
        if cls is None:
            raise UserError(
                f"model.visual_features: {self.visual_features!r} is not a visual encoder "
                f"(choose from {', '.join(visual)})"
            )
        try:
            cls.config_from_options(**dict(self.visual_options))
        except UserError as err:
            raise UserError(f"model.visual_options: {err}") from None
        cams = self.visual_cameras
        if any(not c for c in cams) or len(set(cams)) != len(cams):
            raise UserError(
                f"model.visual_cameras: names must be non-empty and distinct, got {list(cams)}"
            )

    def __hash__(self) -> int:
        # visual_options is a table (dict); hash by value so configs stay usable as keys.
        return hash(json.dumps(dataclasses.asdict(self), sort_keys=True, default=str))

    def visual_encoder_config(self) -> dict[str, Any]:
        """The full option set of the visual encoder (defaults filled in), for comparisons."""
        from collage.features.registry import encoder_class

        cls = encoder_class("visual", self.visual_features)
        return dataclasses.asdict(cls.config_from_options(**dict(self.visual_options)))


@dataclass(frozen=True)
class OptimConfig:
    """Adam on NLL + l2 * ||θ||² (the paper's loss), warmup then cosine decay."""

    lr: float = 1e-4  # robomimic's transformer learning rate
    l2: float = 1e-4  # λ of the loss; applied to weight matrices, not biases or norms
    warmup_steps: int = 500
    min_lr_ratio: float = 0.1
    grad_clip: float = 1.0  # 0 disables

    def __post_init__(self) -> None:
        if self.lr <= 0:
            raise UserError(f"optim.lr: must be positive, got {self.lr}")
        if self.l2 < 0:
            raise UserError(f"optim.l2: must be >= 0, got {self.l2}")
        if self.warmup_steps < 0:
            raise UserError(f"optim.warmup_steps: must be >= 0, got {self.warmup_steps}")
        if not 0 <= self.min_lr_ratio <= 1:
            raise UserError(f"optim.min_lr_ratio: must be in [0, 1], got {self.min_lr_ratio}")
        if self.grad_clip < 0:
            raise UserError(f"optim.grad_clip: must be >= 0, got {self.grad_clip}")


@dataclass(frozen=True)
class TrainConfig:
    """The final-policy training loop."""

    steps: int = 60_000
    batch_size: int = 32
    seed: int = 1234
    checkpoint_every: int = 5_000
    keep_checkpoints: int = 2
    log_every: int = 100
    device: str = "cpu"
    num_threads: int = 0  # torch threads; 0 leaves torch's default

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "checkpoint_every", "keep_checkpoints", "log_every"):
            if getattr(self, name) <= 0:
                raise UserError(f"train.{name}: must be positive, got {getattr(self, name)}")
        if self.num_threads < 0:
            raise UserError(f"train.num_threads: must be >= 0, got {self.num_threads}")
        if self.device != "cpu" and not self.device.startswith("cuda"):
            raise UserError(f"train.device: must be 'cpu' or 'cuda[:N]', got {self.device!r}")


SCORE_REDUCTIONS = ("mean", "sum")


@dataclass(frozen=True)
class ReferenceConfig:
    """Reference policies and the weights they give (paper §3.2 and appendix).

    Each modality's policy trains `epochs` epochs on its retrieved set alone; the target's
    log-likelihood is scored at `score_epochs` (given for 100 epochs and scaled
    proportionally to `epochs`), averaged, and turned into weights by softmax(S / T).
    `reduction` "mean" averages log π(a_t | s, ℓ) over target pairs (default: the scale
    the paper's reported weights need); "sum" is the paper's formula as written.
    """

    epochs: int = 100
    score_epochs: tuple[int, ...] = (60, 70, 80, 90, 100)
    temperature: float = 2.0  # paper: 2 in simulation, 10 on real data
    reduction: str = "mean"
    batch_size: int = 32
    seed: int = 0
    workers: int = 0  # parallel processes; 0 = one per modality, capped by CPU count
    threads_per_worker: int = 1

    def __post_init__(self) -> None:
        if self.epochs <= 0:
            raise UserError(f"reference.epochs: must be positive, got {self.epochs}")
        if not self.score_epochs or any(e <= 0 or e > 100 for e in self.score_epochs):
            raise UserError(
                "reference.score_epochs: must be non-empty, each in 1..100 (on the 100-epoch "
                f"scale), got {list(self.score_epochs)}"
            )
        if self.temperature <= 0:
            raise UserError(f"reference.temperature: must be positive, got {self.temperature}")
        if self.reduction not in SCORE_REDUCTIONS:
            raise UserError(
                f"reference.reduction: must be one of {SCORE_REDUCTIONS}, got {self.reduction!r}"
            )
        for name in ("batch_size", "threads_per_worker"):
            if getattr(self, name) <= 0:
                raise UserError(f"reference.{name}: must be positive, got {getattr(self, name)}")
        if self.workers < 0:
            raise UserError(f"reference.workers: must be >= 0, got {self.workers}")

    def scaled_score_epochs(self) -> tuple[int, ...]:
        """`score_epochs` mapped from the paper's 100-epoch scale onto `epochs` (deduplicated)."""
        scaled = {max(1, round(e * self.epochs / 100)) for e in self.score_epochs}
        return tuple(sorted(scaled))


MODES = ("collage", "na_fusion", "bc", "multitask")


@dataclass(frozen=True)
class DataConfig:
    """What the final policy trains on.

    mode "collage": modality f drawn with probability w_f (from `weights`, a JSON file
    written by `collage weigh`, or `weight_values`), then a window uniformly from
    D_retrieved^f ∪ D_target. "na_fusion": uniform over the union of all retrieved sets and
    the target. "bc": the target alone. "multitask": the target and `prior` together.
    """

    mode: str = "collage"
    target: str = ""
    retrieved: tuple[str, ...] = ()
    modalities: tuple[str, ...] = ()  # names for `retrieved`; default: each path's stem
    prior: str = ""
    weights: str = ""
    weight_values: tuple[float, ...] = ()
    # Embedding-store folders (`collage embed` outputs) of the target and the prior, for
    # a model with visual_features; retrieved windows find their vectors in the prior's.
    target_features: str = ""
    prior_features: str = ""

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise UserError(f"data.mode: must be one of {MODES}, got {self.mode!r}")
        if not self.target:
            raise UserError("data.target: missing (the target demonstrations)")
        if self.mode in ("collage", "na_fusion") and not self.retrieved:
            raise UserError(f"data.retrieved: mode {self.mode!r} needs at least one retrieved set")
        if self.mode == "multitask" and not self.prior:
            raise UserError("data.prior: mode 'multitask' needs the prior dataset")
        if self.modalities and len(self.modalities) != len(self.retrieved):
            raise UserError("data.modalities: must name each entry of data.retrieved")
        if self.mode == "collage":
            if bool(self.weights) == bool(self.weight_values):
                raise UserError(
                    "data.weights: mode 'collage' needs exactly one of weights (a file from "
                    "`collage weigh`) or weight_values"
                )
            if self.weight_values and len(self.weight_values) != len(self.retrieved):
                raise UserError("data.weight_values: needs one weight per retrieved set")
            if any(w < 0 for w in self.weight_values) or (
                self.weight_values and sum(self.weight_values) <= 0
            ):
                raise UserError("data.weight_values: must be >= 0 with a positive sum")


@dataclass(frozen=True)
class RunConfig:
    """A `collage train` run: the TOML file's tables [data], [model], [optim], [train]."""

    data: DataConfig
    out: str = ""
    profile: str = "paper"
    model: ModelConfig = field(default_factory=ModelConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    train: TrainConfig = field(default_factory=TrainConfig)


PROFILES: dict[str, dict[str, Any]] = {
    "paper": {},
    # Small enough to train at tens of steps/s on two CPU cores (see docs/policy.md).
    "cpu": {
        "embed_dim": 128,
        "num_heads": 4,
        "num_layers": 3,
        "lowdim_hidden": 128,
        "resnet_width": 32,
    },
}


def model_profile(name: str, **overrides: Any) -> ModelConfig:
    """The ModelConfig of a named profile ("paper" or "cpu"), with field overrides."""
    if name not in PROFILES:
        raise UserError(f"profile: must be one of {tuple(PROFILES)}, got {name!r}")
    return from_mapping(ModelConfig, {**PROFILES[name], **overrides}, "model")


def from_mapping(cls: type[T], values: Mapping[str, Any], where: str) -> T:
    """Build dataclass `cls` from a mapping, rejecting unknown keys and wrong types."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(values) - names)
    if unknown:
        raise UserError(f"{where}: unknown key(s) {unknown}; known: {sorted(names)}")
    kwargs = {k: check_value(v, hints[k], f"{where}.{k}", from_mapping) for k, v in values.items()}
    try:
        return cls(**kwargs)
    except UserError as err:
        # Value checks name the key ("train.steps: ..."); add the file they came from.
        source = where.split(": ")[0] if ": " in where else ""
        if source and not str(err).startswith(source):
            raise UserError(f"{source}: {err}") from None
        raise


def to_dict(cfg: Any) -> dict[str, Any]:
    """A plain (JSON/TOML-friendly) dict of a config dataclass, tuples as lists."""

    def conv(v: Any) -> Any:
        if isinstance(v, tuple | list):
            return [conv(x) for x in v]
        if isinstance(v, dict):
            return {k: conv(x) for k, x in v.items()}
        return v

    return conv(dataclasses.asdict(cfg))


def run_config_from_mapping(values: Mapping[str, Any], where: str) -> RunConfig:
    """A RunConfig from a parsed TOML document; the model starts from its `profile`."""
    known = {"out", "profile", "data", "model", "optim", "train", "reference"}
    unknown = sorted(set(values) - known)
    if unknown:
        raise UserError(f"{where}: unknown key(s) {unknown}; known: {sorted(known)}")
    for table in ("data", "model", "optim", "train", "reference"):
        if table in values and not isinstance(values[table], Mapping):
            raise UserError(f"{where}: [{table}] must be a table")
    profile = values.get("profile", "paper")
    if not isinstance(profile, str):
        raise UserError(f"{where}: profile must be a string")
    out = values.get("out", "")
    if not isinstance(out, str):
        raise UserError(f"{where}: out must be a string")
    if "data" not in values:
        raise UserError(f"{where}: missing the [data] table")
    model_values = {**PROFILES.get(profile, {}), **values.get("model", {})}
    if profile not in PROFILES:
        raise UserError(f"{where}: profile must be one of {tuple(PROFILES)}, got {profile!r}")
    # [reference] belongs to `collage weigh`; checked here so one file serves both.
    from_mapping(ReferenceConfig, values.get("reference", {}), f"{where}: reference")
    return RunConfig(
        out=out,
        profile=profile,
        data=from_mapping(DataConfig, values["data"], f"{where}: data"),
        model=from_mapping(ModelConfig, model_values, f"{where}: model"),
        optim=from_mapping(OptimConfig, values.get("optim", {}), f"{where}: optim"),
        train=from_mapping(TrainConfig, values.get("train", {}), f"{where}: train"),
    )


def reference_setup_from_mapping(
    values: Mapping[str, Any], where: str
) -> tuple[ModelConfig, OptimConfig, ReferenceConfig]:
    """(model, optim, reference) for `collage weigh` from a TOML document.

    Tables [model], [optim], [reference] and the key `profile`; other keys of a `collage
    train` file ([data], [train], out) are accepted and ignored, so one file can serve both.
    """
    known = {"profile", "model", "optim", "reference", "data", "train", "out"}
    unknown = sorted(set(values) - known)
    if unknown:
        raise UserError(f"{where}: unknown key(s) {unknown}; known: {sorted(known)}")
    profile = values.get("profile", "paper")
    if not isinstance(profile, str) or profile not in PROFILES:
        raise UserError(f"{where}: profile must be one of {tuple(PROFILES)}, got {profile!r}")
    for table in ("model", "optim", "reference"):
        if table in values and not isinstance(values[table], Mapping):
            raise UserError(f"{where}: [{table}] must be a table")
    return (
        from_mapping(ModelConfig, {**PROFILES[profile], **values.get("model", {})},
                     f"{where}: model"),
        from_mapping(OptimConfig, values.get("optim", {}), f"{where}: optim"),
        from_mapping(ReferenceConfig, values.get("reference", {}), f"{where}: reference"),
    )
