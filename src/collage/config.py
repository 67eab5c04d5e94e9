"""Typed experiment configuration read from TOML and validated before any work starts.

A config file has the sections `[run]`, `[data]`, `[features.<modality>]`, `[segment]`,
`[retrieval]`, `[weighting]`, `[policy]` and `[eval]` (README.md, "Configuration").
Every key is checked here: an unknown key, a value of the wrong type or out of range,
an unknown method, or a dataset path that does not exist is a `UserError` naming the
file, the section and the key. `[weighting]` and `[policy]` are typed by the policy
module's own dataclasses; encoder names and options in `[features.*]` are checked by
the runner against the encoder registry, still before any work starts.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import tomllib
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from collage.errors import UserError
from collage.policy.config import (
    PROFILES,
    ModelConfig,
    OptimConfig,
    ReferenceConfig,
    TrainConfig,
    from_mapping,
)
from collage.typecheck import check_value

MODALITIES: tuple[str, ...] = ("visual", "motion", "shape", "language")
STATE_MODALITIES: tuple[str, ...] = ("br", "fr")
DATA_SOURCES: tuple[str, ...] = ("metaworld", "files")
EVAL_ENVS: tuple[str, ...] = ("metaworld", "none")


@dataclass(frozen=True)
class RunConfig:
    """What to run: methods × target tasks × seeds, where outputs go, how many processes."""

    name: str = "run"
    methods: tuple[str, ...] = ("bc", "visual", "na-fusion", "collage")
    seeds: tuple[int, ...] = (0,)
    workers: int = 2  # simulator processes (generation, rollouts); 0 = in this process
    device: str = "cpu"
    # Content-addressed stage outputs; "" means <run dir>/cache. Share it between runs
    # to reuse generated data, embeddings and trained policies.
    cache: str = ""


@dataclass(frozen=True)
class MetaWorldDataConfig:
    """Demonstrations generated with Meta-World's scripted experts."""

    prior_tasks: tuple[str, ...] = ()
    target_tasks: tuple[str, ...] = ()
    prior_demos: int = 10
    target_demos: int = 5
    image_size: int = 64
    camera: str = ""  # "" = the generator's default camera
    seed: int = 0


@dataclass(frozen=True)
class FilesDataConfig:
    """Datasets on disk, read with `collage.data.open_dataset`.

    prior: files or folders forming D_prior. targets: one dataset per target task; the
    first `target_demos` episodes of each are D_target. The reader keys mean what the
    CLI's reader flags mean (`collage.data.reader_options_for` turns this table into
    `ReaderOptions`; empty keeps the default): cameras to load, image_orientation,
    ee_pos_keys (naming keys turns off the state[:3] fallback), state_keys, action_keys,
    instruction_keys, split (RLDS).
    """

    prior: tuple[str, ...] = ()
    targets: tuple[str, ...] = ()
    target_demos: int = 5
    image_orientation: str = "as-stored"
    cameras: tuple[str, ...] = ()
    ee_pos_keys: tuple[str, ...] = ()
    state_keys: tuple[str, ...] = ()
    action_keys: tuple[str, ...] = ()
    instruction_keys: tuple[str, ...] = ()
    split: str = ""


@dataclass(frozen=True)
class DataConfig:
    source: str
    metaworld: MetaWorldDataConfig | None = None
    files: FilesDataConfig | None = None


@dataclass(frozen=True)
class EncoderConfig:
    """One modality's encoder: a registry name (None = the offline default) and options."""

    encoder: str | None = None
    cameras: tuple[str, ...] = ()
    options: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class SegmentConfig:
    epsilon: float = 5e-3
    min_length: int = 20


@dataclass(frozen=True)
class RetrievalConfig:
    k: int = 100  # total sub-trajectories per modality, split over target segments
    per_segment: bool = False  # k per target segment instead of split over them
    pattern: str = "strap"
    metric: str = "euclidean"
    language_threshold: float | None = None  # None = the retrieval module's default
    state_fraction: float = 0.01  # BR / FR: fraction of prior states kept


@dataclass(frozen=True)
class PolicySection:
    """`[policy]`: the policy module's own tables, typed by `collage.policy.config`.

    profile: "cpu" or "paper" (model size); `[policy.model]`, `[policy.optim]` and
    `[policy.train]` override fields of ModelConfig, OptimConfig and TrainConfig. The
    training seed comes from `[run].seeds` and the device from `[run].device`.
    """

    profile: str
    model: ModelConfig
    optim: OptimConfig
    train: TrainConfig


@dataclass(frozen=True)
class EvalConfig:
    env: str = "metaworld"
    episodes: int = 50
    max_steps: int = 500
    seed: int = 0


@dataclass(frozen=True)
class ExperimentConfig:
    """A whole experiment: every section typed and validated."""

    path: str
    text: str
    run: RunConfig
    data: DataConfig
    features: Mapping[str, EncoderConfig]
    segment: SegmentConfig
    retrieval: RetrievalConfig
    weighting: ReferenceConfig
    policy: PolicySection
    eval: EvalConfig

    @property
    def target_tasks(self) -> tuple[str, ...]:
        """Target task names, as the runner reports them."""
        if self.data.metaworld is not None:
            return self.data.metaworld.target_tasks
        assert self.data.files is not None
        return tuple(_target_name(p) for p in self.data.files.targets)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able values (for hashing and for the report)."""
        out = _plain(dataclasses.asdict(self))
        out.pop("text")
        out.pop("path")
        return out

    def digest(self) -> str:
        blob = json.dumps(self.to_dict(), sort_keys=True).encode()
        return hashlib.blake2b(blob, digest_size=8).hexdigest()


def _target_name(path: str) -> str:
    name = Path(path).name
    for suffix in (".hdf5", ".h5"):
        name = name.removesuffix(suffix)
    return name.removesuffix("_demo")


def _plain(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


# --- building typed dataclasses from TOML tables -------------------------------------


def build_dataclass(cls: type, table: Mapping[str, Any], where: str) -> Any:
    """`cls(**table)` with every key known and every value of its annotated type."""
    if not isinstance(table, Mapping):
        raise UserError(f"{where}: expected a table, got {table!r}")
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(table) - set(names))
    if unknown:
        raise UserError(f"{where}: unknown key {unknown[0]!r} (known: {', '.join(names)})")
    kwargs = {
        k: check_value(v, hints[k], f"{where}.{k}", build_dataclass) for k, v in table.items()
    }
    try:
        return cls(**kwargs)
    except TypeError as err:  # a required field is missing
        missing = [
            f.name
            for f in dataclasses.fields(cls)
            if f.name not in kwargs
            and f.default is dataclasses.MISSING
            and f.default_factory is dataclasses.MISSING
        ]
        raise UserError(f"{where}: missing key {missing[0] if missing else err}") from None


def _check(cond: bool, where: str, message: str) -> None:
    if not cond:
        raise UserError(f"{where}: {message}")


def _positive(value: float, where: str) -> None:
    _check(value > 0, where, f"must be > 0, got {value}")


# --- the experiment config -------------------------------------------------------------

_SECTIONS = ("run", "data", "features", "segment", "retrieval", "weighting", "policy", "eval")


def parse_config(
    text: str, path: str = "<config>", *, check_paths: bool = True
) -> ExperimentConfig:
    """Parse and validate a TOML experiment config (no work, no imports of heavy modules).

    Method names are checked against `collage.experiment.methods`. With `check_paths`,
    every dataset path in `[data]` must exist.
    """
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise UserError(f"{path}: not valid TOML ({err})") from None
    unknown = sorted(set(raw) - set(_SECTIONS))
    if unknown:
        raise UserError(f"{path}: unknown section [{unknown[0]}] (known: {', '.join(_SECTIONS)})")
    run = build_dataclass(RunConfig, raw.get("run", {}), f"{path}: [run]")
    _validate_run(run, path)
    data = _parse_data(raw.get("data"), path, check_paths)
    features = _parse_features(raw.get("features", {}), path)
    segment = build_dataclass(SegmentConfig, raw.get("segment", {}), f"{path}: [segment]")
    _positive(segment.epsilon, f"{path}: [segment].epsilon")
    _check(segment.min_length >= 1, f"{path}: [segment].min_length", "must be >= 1")
    retrieval = build_dataclass(RetrievalConfig, raw.get("retrieval", {}), f"{path}: [retrieval]")
    _validate_retrieval(retrieval, path)
    weighting = _from_policy(ReferenceConfig, raw.get("weighting", {}), f"{path}: [weighting]")
    policy = _parse_policy(raw.get("policy", {}), path)
    default_env = "metaworld" if data.source == "metaworld" else "none"
    eval_table = {"env": default_env, **raw.get("eval", {})}
    evaluation = build_dataclass(EvalConfig, eval_table, f"{path}: [eval]")
    _check(
        evaluation.env in EVAL_ENVS,
        f"{path}: [eval].env",
        f"unknown environment {evaluation.env!r} (known: {', '.join(EVAL_ENVS)})",
    )
    _check(
        not (evaluation.env == "metaworld" and data.source != "metaworld"),
        f"{path}: [eval].env",
        "'metaworld' rollouts need [data].source = 'metaworld' (the target tasks must be "
        "Meta-World tasks); use env = 'none' to train without evaluating",
    )
    _check(evaluation.episodes >= 1, f"{path}: [eval].episodes", "must be >= 1")
    _check(evaluation.max_steps >= 1, f"{path}: [eval].max_steps", "must be >= 1")
    return ExperimentConfig(
        path=path,
        text=text,
        run=run,
        data=data,
        features=features,
        segment=segment,
        retrieval=retrieval,
        weighting=weighting,
        policy=policy,
        eval=evaluation,
    )


def load_config(path: str | Path, *, check_paths: bool = True) -> ExperimentConfig:
    """Read and validate the TOML file at `path`."""
    p = Path(path)
    if not p.is_file():
        raise UserError(f"{p}: config file not found")
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise UserError(f"{p}: cannot read ({err})") from None
    return parse_config(text, str(p), check_paths=check_paths)


def _from_policy(cls: type, table: Any, where: str) -> Any:
    """A config type of the policy module, with its errors prefixed by our file/section."""
    _check(isinstance(table, dict), where, "expected a table")
    try:
        return from_mapping(cls, table, where)
    except UserError as err:
        msg = str(err)
        source = where.split(": [")[0] + ": "
        if not msg.startswith(where) and msg.startswith(source):
            msg = msg[len(source):]  # "file: reference.x: ..." -> "file: [weighting]: reference.x"
        raise UserError(msg if msg.startswith(where) else f"{where}: {msg}") from None


_POLICY_KEYS = ("profile", "model", "optim", "train")


def _parse_policy(table: Any, path: str) -> PolicySection:
    where = f"{path}: [policy]"
    _check(isinstance(table, dict), where, "expected a table")
    unknown = sorted(set(table) - set(_POLICY_KEYS))
    _check(not unknown, where, f"unknown key {unknown[:1]} (known: {', '.join(_POLICY_KEYS)})")
    profile = table.get("profile", "cpu")
    _check(
        profile in PROFILES,
        f"{where}.profile",
        f"must be one of {', '.join(PROFILES)}, got {profile!r}",
    )
    model_table = table.get("model", {})
    _check(isinstance(model_table, dict), f"{where}.model", "expected a table")
    model = _from_policy(ModelConfig, {**PROFILES[profile], **model_table}, f"{where}.model")
    optim = _from_policy(OptimConfig, table.get("optim", {}), f"{where}.optim")
    train_table = table.get("train", {})
    _check(isinstance(train_table, dict), f"{where}.train", "expected a table")
    for fixed in ("seed", "device"):
        _check(
            fixed not in train_table,
            f"{where}.train.{fixed}",
            f"set by [run].{fixed}s" if fixed == "seed" else "set by [run].device",
        )
    train = _from_policy(TrainConfig, train_table, f"{where}.train")
    return PolicySection(profile=profile, model=model, optim=optim, train=train)


def _validate_run(run: RunConfig, path: str) -> None:
    from collage.experiment.methods import METHODS

    where = f"{path}: [run]"
    _check(bool(run.methods), f"{where}.methods", "at least one method is needed")
    for name in run.methods:
        _check(
            name in METHODS,
            f"{where}.methods",
            f"unknown method {name!r} (known: {', '.join(METHODS)})",
        )
    _check(len(set(run.methods)) == len(run.methods), f"{where}.methods", "duplicate method")
    _check(bool(run.seeds), f"{where}.seeds", "at least one seed is needed")
    _check(len(set(run.seeds)) == len(run.seeds), f"{where}.seeds", "duplicate seed")
    _check(run.workers >= 0, f"{where}.workers", f"must be >= 0, got {run.workers}")
    _check(
        run.device == "cpu" or run.device.startswith("cuda"),
        f"{where}.device",
        f"must be 'cpu' or 'cuda[:N]', got {run.device!r}",
    )
    _check(bool(run.name) and "/" not in run.name, f"{where}.name", "must be a plain name")


def _parse_data(table: Any, path: str, check_paths: bool) -> DataConfig:
    where = f"{path}: [data]"
    _check(isinstance(table, dict), where, "missing section (set source = 'metaworld' or 'files')")
    rest = dict(table)
    source = rest.pop("source", None)
    _check(
        source in DATA_SOURCES,
        f"{where}.source",
        f"must be one of {', '.join(DATA_SOURCES)}, got {source!r}",
    )
    if source == "metaworld":
        mw = build_dataclass(MetaWorldDataConfig, rest, where)
        _check(bool(mw.prior_tasks), f"{where}.prior_tasks", "at least one prior task is needed")
        _check(bool(mw.target_tasks), f"{where}.target_tasks", "at least one target is needed")
        overlap = sorted(set(mw.prior_tasks) & set(mw.target_tasks))
        _check(not overlap, f"{where}.target_tasks", f"{overlap[:1]} is also a prior task")
        for key in ("prior_tasks", "target_tasks"):
            names = getattr(mw, key)
            _check(len(set(names)) == len(names), f"{where}.{key}", "duplicate task")
        _check(mw.prior_demos >= 1, f"{where}.prior_demos", "must be >= 1")
        _check(mw.target_demos >= 1, f"{where}.target_demos", "must be >= 1")
        _check(8 <= mw.image_size <= 512, f"{where}.image_size", "must be in 8..512")
        return DataConfig(source=source, metaworld=mw)
    files = build_dataclass(FilesDataConfig, rest, where)
    _check(bool(files.prior), f"{where}.prior", "at least one prior dataset path is needed")
    _check(bool(files.targets), f"{where}.targets", "at least one target dataset is needed")
    _check(files.target_demos >= 1, f"{where}.target_demos", "must be >= 1")
    if check_paths:
        base = Path(path).parent if path != "<config>" else Path.cwd()
        for key in ("prior", "targets"):
            for p in getattr(files, key):
                full = Path(p).expanduser()
                full = full if full.is_absolute() else base / full
                _check(
                    full.exists(),
                    f"{where}.{key}",
                    f"dataset {p!r} does not exist (set the path to your copy of the files)",
                )
    names = [_target_name(p) for p in files.targets]
    _check(len(set(names)) == len(names), f"{where}.targets", "two targets share a file name")
    return DataConfig(source=source, files=files)


_ENCODER_KEYS = ("encoder", "cameras")


def _parse_features(table: Any, path: str) -> dict[str, EncoderConfig]:
    where = f"{path}: [features]"
    _check(isinstance(table, dict), where, "expected a table of [features.<modality>]")
    known = (*MODALITIES, *STATE_MODALITIES)
    out: dict[str, EncoderConfig] = {}
    for name in known:
        sub = table.get(name, {})
        _check(isinstance(sub, dict), f"{where}.{name}", "expected a table")
        fixed = {k: v for k, v in sub.items() if k in _ENCODER_KEYS}
        options = {k: v for k, v in sub.items() if k not in _ENCODER_KEYS}
        enc = build_dataclass(EncoderConfig, fixed, f"{path}: [features.{name}]")
        out[name] = dataclasses.replace(enc, options=options)
    unknown = sorted(set(table) - set(known))
    if unknown:
        raise UserError(f"{where}: unknown modality {unknown[0]!r} (known: {', '.join(known)})")
    return out


def _validate_retrieval(r: RetrievalConfig, path: str) -> None:
    where = f"{path}: [retrieval]"
    _check(r.k >= 1, f"{where}.k", f"must be >= 1, got {r.k}")
    _check(
        r.pattern in ("strap", "symmetric"),
        f"{where}.pattern",
        f"must be 'strap' or 'symmetric', got {r.pattern!r}",
    )
    _check(
        r.metric in ("euclidean", "sqeuclidean"),
        f"{where}.metric",
        f"must be 'euclidean' or 'sqeuclidean', got {r.metric!r}",
    )
    if r.language_threshold is not None:
        _check(
            -1.0 <= r.language_threshold <= 1.0,
            f"{where}.language_threshold",
            "must be a cosine similarity in [-1, 1]",
        )
    _check(0.0 < r.state_fraction <= 1.0, f"{where}.state_fraction", "must be in (0, 1]")


def resolve_path(config: ExperimentConfig, p: str) -> Path:
    """A dataset path from the config, relative to the config file's folder."""
    full = Path(p).expanduser()
    if full.is_absolute() or config.path == "<config>":
        return full
    return Path(config.path).parent / full
