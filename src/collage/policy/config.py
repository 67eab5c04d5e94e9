"""Typed configurations for the policy, its training and the reference policies.

Every config is a frozen `@settings` dataclass built from a TOML table by
`collage.settings.validate`, which rejects unknown keys, values of the wrong type and
out-of-range values with a `UserError` naming the key, so a typo fails before any work
starts. Bounds are declared on the fields; checks across fields live in `__post_init__`.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Annotated, Any, ClassVar, Literal

from pydantic import Field

from collage.errors import UserError
from collage.policy.mixing import MIXINGS
from collage.settings import (
    COUNT_MAX,
    IMAGE_SIZE_MAX,
    LearningRate,
    NonNegative,
    Positive,
    Seed,
    check_image_memory,
    check_threads,
    keyed_unless_default,
    plain,
    settings,
    validate,
)


@settings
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
    # square resize of camera frames; 0 keeps the data's resolution
    image_size: Annotated[int, Field(ge=0, le=IMAGE_SIZE_MAX)] = 0
    frame_stack: Annotated[
        Positive, Field(description="Observations of context, s_{t-h+1..t}.")
    ] = 5
    action_chunk: Annotated[Positive, Field(description="Actions predicted, a_{t..t+h-1}.")] = 5
    embed_dim: Positive = 256
    num_heads: Positive = 4
    num_layers: Positive = 8
    dropout: Annotated[float, Field(ge=0.0, lt=1.0)] = 0.1
    gmm_modes: Positive = 5
    min_std: Annotated[float, Field(gt=0.0, le=10.0)] = 1e-4  # robomimic's GMM min_std
    lowdim_hidden: Positive = 256
    # channels of ResNet-18's first stage (64 = the standard net); GroupNorm needs /16
    resnet_width: Annotated[int, Field(gt=0, le=COUNT_MAX, multiple_of=16)] = 64
    spatial_keypoints: Positive = 32
    image_feature_dim: Positive = 64
    text_dim: Positive = 384  # width of the instruction embedding (MiniLM)
    visual_features: str = ""  # a visual encoder's registry name; "" = off
    visual_options: Mapping[str, Any] = field(default_factory=dict)
    visual_cameras: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.embed_dim % self.num_heads:
            raise ValueError(
                f"embed_dim {self.embed_dim} is not divisible by num_heads {self.num_heads}"
            )
        if not self.obs_keys and not self.cameras and not self.visual_features:
            raise ValueError("needs at least one of obs_keys, cameras or visual_features")
        self._check_visual()

    def _check_visual(self) -> None:
        if not self.visual_features:
            for name in ("visual_options", "visual_cameras"):
                if getattr(self, name):
                    raise ValueError(f"{name}: set only with visual_features")
            return
        from collage.features.registry import ENCODERS

        visual = sorted(n for m, n in ENCODERS if m == "visual")
        cls = ENCODERS.get(("visual", self.visual_features))
        if cls is None:
            raise ValueError(
                f"visual_features: {self.visual_features!r} is not a visual encoder "
                f"(choose from {', '.join(visual)})"
            )
        try:
            cls.config_from_options(where="visual_options", **dict(self.visual_options))
        except UserError as err:
            raise ValueError(str(err)) from None
        cams = self.visual_cameras
        if any(not c for c in cams) or len(set(cams)) != len(cams):
            raise ValueError(
                f"visual_cameras: names must be non-empty and distinct, got {list(cams)}"
            )

    def __hash__(self) -> int:
        # visual_options is a table (dict); hash by value so configs stay usable as keys.
        return hash(json.dumps(dataclasses.asdict(self), sort_keys=True, default=str))

    def visual_encoder_config(self) -> dict[str, Any]:
        """The full option set of the visual encoder (defaults filled in), for comparisons."""
        from collage.features.registry import encoder_class

        cls = encoder_class("visual", self.visual_features)
        return dataclasses.asdict(cls.config_from_options(**dict(self.visual_options)))


@settings
@dataclass(frozen=True)
class OptimConfig:
    """Adam on NLL + l2 * ||θ||² (the paper's loss), warmup then cosine decay.

    warmup_steps: None (the default) scales with the training: 10% of its steps, at most
    `WARMUP_CAP` (500), so a 60,000-step paper run warms up for 500 steps and a 600-step
    CPU run for 60. The rule is the same for final and reference policies (whose steps
    are epochs × batches per epoch). An explicit number is used as given.
    """

    lr: LearningRate = 1e-4  # robomimic's transformer learning rate
    # λ of the loss; applied to weight matrices, not biases or norms
    l2: Annotated[float, Field(ge=0.0, le=1e3)] = 1e-4
    warmup_steps: NonNegative | None = None
    min_lr_ratio: Annotated[float, Field(ge=0.0, le=1.0)] = 0.1
    grad_clip: Annotated[float, Field(ge=0.0)] = 1.0  # 0 disables

    def warmup_for(self, total_steps: int) -> int:
        """The warm-up steps of a training of `total_steps` (see the class docstring)."""
        if self.warmup_steps is not None:
            return self.warmup_steps
        return min(WARMUP_CAP, -(-total_steps * WARMUP_SHARE_PERCENT // 100))


def warmup_note(optim: OptimConfig, total_steps: int, what: str = "the training") -> str:
    """A warning when an explicit warm-up covers the whole training ("" when it does not):
    the learning rate then never reaches optim.lr."""
    warmup = optim.warmup_for(total_steps)
    # The default is never the user's to fix (a 1-step training's 1 warm-up step still
    # reaches optim.lr), and this note's advice is to leave it unset.
    if optim.warmup_steps is None or warmup < total_steps:
        return ""
    peak = optim.lr * total_steps / max(1, warmup)
    return (
        f"optim.warmup_steps = {warmup} is not shorter than {what} ({total_steps} "
        f"steps): the learning rate peaks at {peak:.3g}, not optim.lr = {optim.lr:g}; "
        "leave warmup_steps unset for the default (10% of the steps, at most 500)"
    )


# The default warm-up: this share of a training's steps, capped (robomimic-scale runs keep
# the 500 steps the project used before the rule).
WARMUP_SHARE_PERCENT = 10
WARMUP_CAP = 500


Device = Annotated[str, Field(pattern=r"^(cpu|cuda(:[0-9]+)?)$")]


@settings
@dataclass(frozen=True)
class TrainConfig:
    """The final-policy training loop."""

    steps: Annotated[Positive, Field(description="Optimizer steps of the training.")] = 60_000
    batch_size: Annotated[Positive, Field(description="Windows per batch.")] = 32
    seed: Annotated[Seed, Field(description="Seed of the weights and the sampler.")] = 1234
    checkpoint_every: Annotated[
        Positive, Field(description="Steps between checkpoints (a resume starts from one).")
    ] = 5_000
    keep_checkpoints: Annotated[Positive, Field(description="Checkpoints kept on disk.")] = 2
    log_every: Annotated[Positive, Field(description="Steps between metric lines.")] = 100
    device: Annotated[Device, Field(description="Where it trains: cpu or cuda[:N].")] = "cpu"
    num_threads: Annotated[
        NonNegative, Field(description="torch threads (0: torch's default).")
    ] = 0

    def __post_init__(self) -> None:
        check_threads("num_threads", self.num_threads)


@settings
@dataclass(frozen=True)
class ReferenceConfig:
    """Reference policies and the weights they give (paper §3.2 and appendix).

    Each modality's policy trains `epochs` epochs on its retrieved set alone; the target's
    log-likelihood is scored at `score_epochs` (given for 100 epochs and scaled
    proportionally to `epochs`), averaged, and turned into weights by softmax(S / T).
    `reduction` "mean" averages log π(a_t | s, ℓ) over target pairs (default: the scale
    the paper's reported weights need); "sum" is the paper's formula as written.
    """

    epochs: Annotated[Positive, Field(description="Training epochs of each reference policy.")] = (
        100
    )
    score_epochs: Annotated[
        tuple[Annotated[int, Field(ge=1, le=100)], ...],
        Field(
            min_length=1,
            description="Epochs the target is scored at, on the 100-epoch scale (each 1..100).",
        ),
    ] = (60, 70, 80, 90, 100)
    temperature: Annotated[
        float, Field(gt=0.0, description="Softmax temperature T (paper: 2 simulation, 10 real).")
    ] = 2.0
    reduction: Annotated[
        Literal["mean", "sum"],
        Field(description="Per-pair mean (default) or the paper's sum over target pairs."),
    ] = "mean"
    # S summed over the action dimensions grows with them, so one T means different things
    # for 7-d and 26-d actions; "per-dimension" divides S by the target's action width
    # before the softmax (weights only: the reference policies are reused).
    score_scale: Annotated[
        Literal["sum", "per-dimension"],
        Field(
            description="The score S as summed over the action dimensions (the paper's) "
            "or per dimension (S / action width) before softmax(S / T)."
        ),
    ] = keyed_unless_default("sum")
    batch_size: Annotated[Positive, Field(description="Windows per reference batch.")] = 32
    seed: Annotated[Seed, Field(description="Seed of every reference policy.")] = 0
    workers: Annotated[
        NonNegative,
        Field(description="Parallel reference trainings (0: one per modality, capped by CPUs)."),
    ] = 0
    threads_per_worker: Annotated[
        Positive, Field(description="torch threads of each reference training.")
    ] = 1

    # Read by the softmax alone: the reference policies' training and scoring never do.
    WEIGH_ONLY: ClassVar[tuple[str, ...]] = ("temperature", "score_scale")

    def __post_init__(self) -> None:
        check_threads("workers", self.workers)
        check_threads("threads_per_worker", self.threads_per_worker)

    def for_references(self) -> ReferenceConfig:
        """This config with its WEIGH_ONLY fields at their defaults: what a reference stage
        is keyed by, so another temperature or score scale reuses every reference policy
        and only the weigh stage reruns."""
        defaults = {
            f.name: f.default for f in dataclasses.fields(self) if f.name in self.WEIGH_ONLY
        }
        return dataclasses.replace(self, **defaults)

    def scaled_score_epochs(self) -> tuple[int, ...]:
        """`score_epochs` mapped from the paper's 100-epoch scale onto `epochs` (deduplicated)."""
        scaled = {max(1, round(e * self.epochs / 100)) for e in self.score_epochs}
        return tuple(sorted(scaled))


@settings
@dataclass(frozen=True)
class TrainDataConfig:
    """What the final policy trains on; `mode` is a mixing of `collage.policy.mixing`.

    "weighted" (COLLAGE): retrieved set f drawn with probability w_f (from `weights`, a
    JSON file written by `collage weigh`, or `weight_values`), then a window uniformly from
    D_retrieved^f ∪ D_target. "union": uniform over all retrieved sets and the target.
    "target": the target alone. "prior": the target and `prior` together.
    """

    mode: str = "weighted"
    target: str = ""
    retrieved: tuple[str, ...] = ()
    modalities: tuple[str, ...] = ()  # names for `retrieved`; default: each path's stem
    prior: str = ""
    weights: str = ""
    weight_values: tuple[Annotated[float, Field(ge=0.0)], ...] = ()
    # weighted mode: the probability of drawing from D_target alone (the fallback
    # candidate of collage.weighting); the sets' weights are scaled to the rest.
    target_weight: Annotated[float, Field(ge=0.0, le=1.0)] = 0.0
    # Embedding-store folders (`collage embed` outputs) of the target and the prior, for
    # a model with visual_features; retrieved windows find their vectors in the prior's.
    target_features: str = ""
    prior_features: str = ""

    def __post_init__(self) -> None:
        mixing = MIXINGS.get(self.mode)
        if mixing is None:
            raise ValueError(f"mode: must be one of {', '.join(MIXINGS)}, got {self.mode!r}")
        if not self.target:
            raise ValueError("target: missing (the target demonstrations)")
        if mixing.uses_sets and not self.retrieved:
            raise ValueError(f"retrieved: mode {self.mode!r} needs at least one retrieved set")
        if mixing.uses_prior and not self.prior:
            raise ValueError(f"prior: mode {self.mode!r} needs the prior dataset")
        if self.modalities and len(self.modalities) != len(self.retrieved):
            raise ValueError("modalities: must name each entry of retrieved")
        if mixing.weighted:
            if bool(self.weights) == bool(self.weight_values):
                raise ValueError(
                    f"weights: mode {self.mode!r} needs exactly one of weights (a file from "
                    "`collage weigh`) or weight_values"
                )
            if self.weight_values and len(self.weight_values) != len(self.retrieved):
                raise ValueError("weight_values: needs one weight per retrieved set")
            if self.weight_values and sum(self.weight_values) + self.target_weight <= 0:
                raise ValueError("weight_values: must have a positive sum")
        elif self.target_weight:
            raise ValueError(f"target_weight: only with a weighted mode, not {self.mode!r}")


@settings
@dataclass(frozen=True)
class TrainRunConfig:
    """A `collage train` run: the TOML file's tables [data], [model], [optim], [train]."""

    data: TrainDataConfig
    out: str = ""
    profile: str = "paper"
    model: ModelConfig = field(default_factory=ModelConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    train: TrainConfig = field(default_factory=TrainConfig)


log = logging.getLogger(__name__)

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
    return validate(ModelConfig, {**PROFILES[name], **overrides}, "model")


def check_policy_memory(where: str, model: ModelConfig, batch_size: int) -> None:
    """A batch's camera frames (batch × frame_stack × cameras images of `image_size`)
    must fit in this machine's memory; image_size 0 (the data's own) is checked when the
    data is read."""
    frames = batch_size * model.frame_stack * len(model.cameras)
    if model.image_size and frames:
        check_image_memory(where, model.image_size, frames, "batch_size")


def to_dict(cfg: Any) -> dict[str, Any]:
    """A plain (JSON/TOML-friendly) dict of a config dataclass, tuples as lists."""
    return plain(cfg)


# An experiment config's sections that `collage train` / `weigh` have no use for: such a
# file is read for its [policy] and [weighting] alone.
_EXPERIMENT_ONLY = ("run", "features", "segment", "retrieval", "eval", "resources")
_POLICY_TABLES = ("profile", "model", "optim", "train")


def unified_document(values: Mapping[str, Any], where: str) -> dict[str, Any]:
    """A `collage train` / `weigh` document in the one schema of the experiment config:
    `[policy]`'s profile, model, optim and train (also accepted at the top, as a train
    file writes them; `[policy.X]` wins where both are given) and `[weighting]`.
    `[reference]`, the name before, is still read, with a deprecation line."""
    doc = {k: v for k, v in values.items() if k not in _EXPERIMENT_ONLY}
    policy = doc.pop("policy", {})
    if not isinstance(policy, Mapping):
        raise UserError(f"{where}: [policy] must be a table")
    if unknown := sorted(set(policy) - set(_POLICY_TABLES)):
        raise UserError(
            f"{where}: [policy]: unknown key {unknown[0]!r} (known: {', '.join(_POLICY_TABLES)})"
        )
    for key, value in policy.items():
        both = isinstance(value, Mapping) and isinstance(doc.get(key), Mapping)
        doc[key] = {**doc[key], **value} if both else value
    if "reference" in doc:
        log.warning(
            "%s: [reference] is deprecated; name the table [weighting], as an experiment "
            "config does",
            where,
        )
        old, new = doc.pop("reference"), doc.get("weighting", {})
        both = isinstance(old, Mapping) and isinstance(new, Mapping)
        doc["weighting"] = {**new, **old} if both else old
    return doc


def _tables(values: Mapping[str, Any], known: set[str], where: str) -> str:
    """Check a `collage train`/`weigh` document's top level; return its profile."""
    unknown = sorted(set(values) - known)
    if unknown:
        raise UserError(f"{where}: unknown key {unknown[0]!r} (known: {', '.join(sorted(known))})")
    for table in ("data", "model", "optim", "train", "weighting"):
        if table in values and not isinstance(values[table], Mapping):
            raise UserError(f"{where}: [{table}] must be a table")
    profile = values.get("profile", "paper")
    if not isinstance(profile, str) or profile not in PROFILES:
        raise UserError(f"{where}: profile must be one of {', '.join(PROFILES)}, got {profile!r}")
    return profile


def run_config_from_mapping(values: Mapping[str, Any], where: str) -> TrainRunConfig:
    """A TrainRunConfig from a parsed TOML document; the model starts from its `profile`."""
    values = unified_document(values, where)
    known = {"out", "profile", "data", "model", "optim", "train", "weighting"}
    profile = _tables(values, known, where)
    out = values.get("out", "")
    if not isinstance(out, str):
        raise UserError(f"{where}: out must be a string")
    if "data" not in values:
        raise UserError(f"{where}: missing the [data] table")
    # [weighting] belongs to `collage weigh`; checked here so one file serves both.
    validate(ReferenceConfig, values.get("weighting", {}), f"{where}: [weighting]")
    run = TrainRunConfig(
        out=out,
        profile=profile,
        data=validate(TrainDataConfig, values["data"], f"{where}: [data]"),
        model=validate(
            ModelConfig, {**PROFILES[profile], **values.get("model", {})}, f"{where}: [model]"
        ),
        optim=validate(OptimConfig, values.get("optim", {}), f"{where}: [optim]"),
        train=validate(TrainConfig, values.get("train", {}), f"{where}: [train]"),
    )
    check_policy_memory(f"{where}: [train]", run.model, run.train.batch_size)
    return run


def reference_setup_from_mapping(
    values: Mapping[str, Any], where: str
) -> tuple[ModelConfig, OptimConfig, ReferenceConfig]:
    """(model, optim, reference) for `collage weigh` from a TOML document.

    Tables [model], [optim], [weighting] and the key `profile` (or an experiment config's
    [policy] and [weighting]: `unified_document`); other keys of a `collage train` file
    ([data], [train], out) are accepted and ignored, so one file can serve both.
    """
    values = unified_document(values, where)
    known = {"profile", "model", "optim", "weighting", "data", "train", "out"}
    profile = _tables(values, known, where)
    return (
        validate(
            ModelConfig, {**PROFILES[profile], **values.get("model", {})}, f"{where}: [model]"
        ),
        validate(OptimConfig, values.get("optim", {}), f"{where}: [optim]"),
        validate(ReferenceConfig, values.get("weighting", {}), f"{where}: [weighting]"),
    )
