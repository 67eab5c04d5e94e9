"""The experiment configuration: TOML, typed and validated before any work starts.

Sections: `[run]`, `[data]`, `[features.<modality>]`, `[segment]`, `[retrieval]`,
`[weighting]`, `[policy]`, `[eval]` and `[resources.<stage>]` (docs/configuration.md,
"Configuration reference"). Every table is a `@settings` dataclass checked by `collage.settings`: an
unknown key, a value of the wrong type or out of range, an unknown method or modality,
an encoder option its encoder does not have, or a dataset path that does not exist is a
`UserError` naming the file, the section and the key. What needs the data itself
(cameras, depth, instructions) is checked by the runner, still before any work.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BeforeValidator, Field

from collage.data.options import ReaderKeys, Selection
from collage.envs.libero.tasks import SUITES as LIBERO_SUITES
from collage.errors import UserError
from collage.experiment.executors import EXECUTORS
from collage.experiment.methods import METHODS
from collage.modalities import FUSED, MODALITIES
from collage.policy.config import (
    PROFILES,
    Device,
    ModelConfig,
    OptimConfig,
    ReferenceConfig,
    TrainConfig,
    check_policy_memory,
)
from collage.retrieval.kinds import RetrievalOptions
from collage.retrieval.segment import SegmentParams
from collage.settings import (
    COUNT_MAX,
    GPUS_MAX,
    MEMORY_GB_MAX,
    NonNegative,
    Positive,
    Seed,
    apply_overrides,
    check_threads,
    plain,
    settings,
    validate,
)

DATA_SOURCES: tuple[str, ...] = ("metaworld", "files")


def _known(registry: Mapping[str, Any] | Sequence[str], what: str) -> AfterValidator:
    def check(value: str) -> str:
        if value not in registry:
            raise ValueError(f"unknown {what} {value!r} (known: {', '.join(registry)})")
        return value

    return AfterValidator(check)


def _distinct(values: Sequence[Any], what: str) -> None:
    dup = [v for i, v in enumerate(values) if v in values[:i]]
    if dup:
        raise ValueError(f"{what} {dup[0]!r} is listed twice")


MethodName = Annotated[str, _known(METHODS, "method")]
# `[data].relevant`: per target task, the prior tasks (Episode.task: a Meta-World task, else
# the instruction) whose frames count as relevant to it in the report's retrieval
# precision. Read by the report only, never by a stage (so it moves no stage key).
Relevance = dict[str, Annotated[tuple[str, ...], Field(min_length=1)]]


def _check_relevant(relevant: Mapping[str, Sequence[str]], targets: Sequence[str]) -> None:
    for target, tasks in relevant.items():
        if target not in targets:
            raise ValueError(
                f"relevant: {target!r} is not a target task (targets: {', '.join(targets)})"
            )
        _distinct(tuple(tasks), f"relevant.{target}: task")


ModalityName = Annotated[str, _known(MODALITIES, "modality")]


@settings
@dataclass(frozen=True)
class RunConfig:
    """What to run and where: methods × target tasks × seeds, the executor and its room."""

    name: Annotated[str, Field(pattern=r"^[^/\\]+$")] = "run"
    methods: Annotated[tuple[MethodName, ...], Field(min_length=1)] = (
        "bc",
        "visual",
        "na-fusion",
        "collage",
    )
    seeds: Annotated[tuple[Seed, ...], Field(min_length=1)] = (0,)
    # The modalities NA-Fusion and COLLAGE fuse (default: the paper's four); data without
    # depth and masks (Bridge, DROID, the official LIBERO files) fuses fewer.
    fuse: Annotated[tuple[ModalityName, ...], Field(min_length=1)] = FUSED
    workers: NonNegative = 2  # simulator processes of generation and rollouts; 0: in process
    # Reference and final policies, rollouts, S-DTW retrieval, and the default of
    # [features.<modality>].device (encoders and their fits)
    device: Device = "cpu"
    # Content-addressed stage outputs; "": $COLLAGE_CACHE, else the user's cache folder
    # ($XDG_CACHE_HOME or ~/.cache, /collage/stages), shared by every run of this user
    # (a run folder made with its own cache/ keeps it). Share it between runs (and, for
    # Ray, between machines) to reuse data, embeddings and policies.
    cache: str = ""
    executor: Annotated[str, _known(EXECUTORS, "executor")] = "local"
    ray_address: str = ""  # "": the running cluster; "local": start one for this run
    cpus: NonNegative = 0  # local executor: cores to pack stages onto (0: all)
    memory_gb: Annotated[float, Field(ge=0.0, le=MEMORY_GB_MAX)] = 0.0  # 0 = not limited
    retries: NonNegative = 2  # attempts after a stage's worker dies

    def __post_init__(self) -> None:
        check_threads("workers", self.workers)
        check_threads("cpus", self.cpus)
        _distinct(self.methods, "methods: method")
        _distinct(self.seeds, "seeds: seed")
        _distinct(self.fuse, "fuse: modality")


@settings
@dataclass(frozen=True)
class MetaWorldDataConfig:
    """Demonstrations generated with Meta-World's scripted experts."""

    prior_tasks: Annotated[tuple[str, ...], Field(min_length=1)] = ()
    target_tasks: Annotated[tuple[str, ...], Field(min_length=1)] = ()
    prior_demos: Positive = 10
    target_demos: Positive = 5
    image_size: Annotated[int, Field(ge=8, le=512)] = 64
    camera: str = ""  # "" = the generator's default camera
    seed: Seed = 0
    # A positive control (opt-in): the prior also holds this many demonstrations of each
    # target task itself, generated from `control_seed` (default seed + 1), so they are
    # other demonstrations than D_target's. 0: off, and a target task in the prior is
    # refused.
    control_demos: NonNegative = 0
    control_seed: Seed | None = None
    relevant: Relevance = field(default_factory=dict)

    def __post_init__(self) -> None:
        _distinct(self.prior_tasks, "prior_tasks: task")
        _distinct(self.target_tasks, "target_tasks: task")
        overlap = [t for t in self.target_tasks if t in self.prior_tasks]
        if overlap:
            raise ValueError(
                f"target_tasks: {overlap[0]!r} is also a prior task (a positive control "
                "adds the targets' own demonstrations with control_demos instead)"
            )
        _check_relevant(self.relevant, self.target_tasks)
        if self.control_seed is not None and not self.control_demos:
            raise ValueError("control_seed: set only with control_demos")
        if self.control_demos and self.resolved_control_seed >= 2**32:
            raise ValueError(f"seed: {self.seed} + 1 (the control's seed) is not below 2^32")
        if self.control_demos and self.resolved_control_seed == self.seed:
            raise ValueError(
                f"control_seed: {self.seed} is the targets' seed, so the control's "
                "demonstrations would be D_target's own (copies retrieved for themselves)"
            )

    @property
    def resolved_control_seed(self) -> int:
        return self.seed + 1 if self.control_seed is None else self.control_seed


@settings
@dataclass(frozen=True)
class DataEntry(Selection):
    """One dataset of `[data].prior` or `[data].targets`: a path, or a table that also says
    what of it is read, so nothing needs converting first. Every key but `path` is the
    `ReaderOptions` field of its name (`reader_fields`), the selection `collage convert`
    makes with its flags:

    tasks / exclude_tasks: keep / leave out the episodes of these tasks (Episode.task: the
    provenance task, else the instruction); episodes: indices and ranges as `convert
    --episodes` takes them ("0-2,7", positions as `collage info` counts them);
    skip_missing: leave out episodes whose files are absent; cameras: the cameras to load
    ([]: none, low-dimensional data only; unset: [data].cameras, else all), by the run's
    names or the dataset's; camera_map: { run name = "dataset's name" }, the name
    retrieval ([features.*].cameras) and the policy ([policy.model].cameras) use;
    data_path_template / video_path_template: LeRobot: replace meta/info.json's
    data_path / video_path for a dataset whose template misses its files.
    """

    path: Annotated[str, Field(min_length=1)]
    # tasks, exclude_tasks, episodes, skip_missing, data_path_template,
    # video_path_template: Selection's (the reader flags' too)
    cameras: tuple[str, ...] | None = None
    camera_map: dict[str, Annotated[str, Field(min_length=1)]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        from collage.data.options import parse_ranges

        _distinct(self.tasks or (), "tasks: task")
        _distinct(self.exclude_tasks or (), "exclude_tasks: task")
        if both := sorted(set(self.tasks or ()) & set(self.exclude_tasks or ())):
            raise ValueError(f"exclude_tasks: {both[0]!r} is also in tasks")
        if self.episodes.strip():
            try:
                parse_ranges(self.episodes)
            except UserError as err:
                raise ValueError(f"episodes: {str(err).removeprefix('--episodes: ')}") from None
        _distinct(tuple(self.camera_map.values()), "camera_map: camera")
        _distinct(self.cameras or (), "cameras: camera")

    def reader_fields(self, cameras: Sequence[str] | None = None) -> dict[str, Any]:
        """The `ReaderOptions` fields this entry sets; none for a plain path (its data
        stage, and so its key, stay what they were). `cameras`: `[data].cameras`, which
        the entry's `cameras` replaces and its `camera_map` translates too."""
        from collage.data.options import parse_ranges

        out = {
            f.name: getattr(self, f.name)
            for f in dataclasses.fields(self)
            if f.name != "path" and getattr(self, f.name) != _default(f)
        }
        if "episodes" in out:
            out["episodes"] = parse_ranges(out["episodes"])
        chosen = (
            self.cameras
            if self.cameras is not None
            else (tuple(cameras) if cameras and self.camera_map else None)
        )
        if chosen is not None:  # the run's names or the dataset's; the reader loads by these
            out["cameras"] = tuple(self.camera_map.get(c, c) for c in chosen)
        if "camera_map" in out:
            out["camera_map"] = tuple(sorted(self.camera_map.items()))
        return out

    def as_written(self) -> str | dict[str, Any]:
        """The entry as a config writes it: the path alone, or the keys set (a run
        folder's config.json compares equal to one written before entries had keys)."""
        keys = {
            f.name: plain(getattr(self, f.name))
            for f in dataclasses.fields(self)
            if f.name != "path" and getattr(self, f.name) != _default(f)
        }
        return {"path": self.path, **keys} if keys else self.path


def _default(f: dataclasses.Field[Any]) -> Any:
    factory = f.default_factory
    return f.default if factory is dataclasses.MISSING else factory()


def _entry(value: Any) -> Any:
    """A plain path is the entry `{ path = ... }`. (A validator's output is checked in
    Python's strict mode, where only a tuple is a tuple: TOML's lists become tuples.)"""
    if isinstance(value, str):
        return {"path": value}
    if not isinstance(value, dict):
        raise ValueError(
            f'expected a path or a table like {{ path = "...", tasks = [...] }}, got {value!r}'
        )
    return {k: tuple(v) if isinstance(v, list) else v for k, v in value.items()}


Entry = Annotated[DataEntry, BeforeValidator(_entry)]


@settings
@dataclass(frozen=True)
class FilesDataConfig(ReaderKeys):
    """Datasets on disk, read with `collage.data.open_dataset`.

    prior: files or folders forming D_prior. targets: one dataset per target task; the
    first `target_demos` episodes of each are D_target. Each entry is a path or a
    `DataEntry` table selecting what of it is read. The reader keys mean what the
    CLI's reader flags mean (`collage.data.reader_options_for` turns this table into
    `ReaderOptions`; empty keeps the default) and hold for every entry: cameras to load
    (an entry's own `cameras` wins), image_orientation, ee_pos_keys (naming keys turns
    off the state[:3] fallback), state_keys, action_keys, instruction_keys, split (RLDS).
    """

    prior: Annotated[tuple[Entry, ...], Field(min_length=1)] = ()
    targets: Annotated[tuple[Entry, ...], Field(min_length=1)] = ()
    target_demos: Positive = 5
    # image_orientation, cameras, ee_pos_keys, state_keys, action_keys, instruction_keys,
    # split: ReaderKeys's (the reader flags' too)
    relevant: Relevance = field(default_factory=dict)


@dataclass(frozen=True)
class DataConfig:
    source: str
    metaworld: MetaWorldDataConfig | None = None
    files: FilesDataConfig | None = None


@settings
@dataclass(frozen=True)
class ShardingConfig:
    """`[features]`'s own keys: how the prior's embedding is split into stages.

    shard_episodes: each per-frame modality's prior embedding becomes one stage per range
    of this many episodes (its store's 2,048-row blocks that begin there) and a join stage
    that makes them one store, the unsharded one's bytes; 0 = one stage. It changes the
    graph (its keys), so it lives here, not under [resources], which keys ignore."""

    shard_episodes: NonNegative = 0


@dataclass(frozen=True)
class EncoderConfig:
    """One modality's encoder: a registry name (the modality's default when None), the
    cameras to average, the encoder's own options (checked against its Config), and the
    torch device it embeds and fits on ([run].device unless set)."""

    encoder: str
    cameras: tuple[str, ...] = ()
    options: Mapping[str, Any] = field(default_factory=dict)
    device: str = "cpu"


@settings
@dataclass(frozen=True)
class _EncoderKeys:
    encoder: str | None = None
    cameras: tuple[str, ...] = ()
    device: Device | None = None


@settings
@dataclass(frozen=True)
class SegmentSection(SegmentParams):
    """The experiment config's `[segment]` table: how targets split (SegmentParams, the
    segment stage's fields) and which segment the report's matches figures show."""

    # this segment only (its index in the target's segments.json); None: every segment
    preview: Annotated[int, Field(ge=0, le=COUNT_MAX)] | None = None

    def params(self) -> SegmentParams:
        """The segmentation alone (what the segment stage is keyed by)."""
        return SegmentParams(
            **{f.name: getattr(self, f.name) for f in dataclasses.fields(SegmentParams)}
        )


@settings
@dataclass(frozen=True)
class PolicySection:
    """`[policy]`: profile ("cpu" or "paper", the model size) and the policy module's own
    tables; `[policy.model]`, `[policy.optim]`, `[policy.train]` override ModelConfig,
    OptimConfig and TrainConfig fields. The seed comes from `[run].seeds`, the device
    from `[run].device`, torch threads from `[resources.train].threads`."""

    profile: Literal["cpu", "paper"]
    model: ModelConfig
    optim: OptimConfig
    train: TrainConfig


@settings
@dataclass(frozen=True)
class EvalConfig:
    """Rollouts: `env` "metaworld" (its own tasks), "libero" (`suite`, official init states;
    targets are matched to LIBERO tasks by file name or instruction) or "none".
    max_steps: None is the environment's limit (Meta-World 500; LIBERO per suite, e.g.
    libero_10 520). video: record episode 0 of each evaluation into its stage folder."""

    env: Literal["metaworld", "libero", "none"] = "metaworld"
    episodes: Positive = 50
    max_steps: Positive | None = None
    seed: Seed = 0
    suite: Annotated[str, _known(LIBERO_SUITES, "LIBERO suite")] | None = None
    settle_steps: NonNegative = 10  # LIBERO: no-op steps before control
    video: bool = False
    # Learning curves: also roll out the training's snapshots at these steps (each at
    # most [policy.train].steps; the last step is the final policy, always evaluated).
    # Every point is a checkpoint of the one training, with its schedule over all steps.
    at_steps: tuple[Positive, ...] = ()
    # rollouts at the snapshots before the last step (None: `episodes`)
    curve_episodes: Positive | None = None
    # Offline evaluation: leave-one-out over D_target, every fold's segments, retrieval,
    # weights and policies from the other demonstrations, scored on the held-out one.
    # None: on exactly when env = "none" (nothing else compares the methods then).
    offline: bool | None = None
    # The leave-one-out folds it runs: the first k target demonstrations, each held out
    # once (1 <= k <= [data].target_demos; None: every demonstration). Each fold repeats
    # the per-target pipeline (references, weights, every method's training).
    offline_folds: Annotated[int, Field(ge=1, le=COUNT_MAX)] | None = None

    @property
    def offline_on(self) -> bool:
        return self.env == "none" if self.offline is None else self.offline

    def folds(self, target_demos: int) -> int:
        """How many leave-one-out folds the offline evaluation runs (0: it is off)."""
        if not self.offline_on:
            return 0
        return target_demos if self.offline_folds is None else self.offline_folds

    def __post_init__(self) -> None:
        _distinct(self.at_steps, "at_steps: step")

    def snapshot_steps(self, steps: int) -> tuple[int, ...]:
        """The curve's points before the final step, in order."""
        return tuple(sorted(s for s in self.at_steps if s < steps))


@settings
@dataclass(frozen=True)
class StageResources:
    """`[resources.<stage>]`: what one stage of that kind occupies (see
    collage.experiment.graph.Resources). threads are part of the stage's key."""

    threads: Positive | None = None
    memory_gb: Annotated[float, Field(ge=0.0, le=MEMORY_GB_MAX)] | None = None
    gpus: Annotated[float, Field(ge=0.0, le=GPUS_MAX)] | None = None

    def __post_init__(self) -> None:
        check_threads("threads", self.threads)


@dataclass(frozen=True)
class ExperimentConfig:
    """A whole experiment: every section typed and validated."""

    path: str
    text: str
    run: RunConfig
    data: DataConfig
    features: Mapping[str, EncoderConfig]
    segment: SegmentSection
    retrieval: RetrievalOptions
    weighting: ReferenceConfig
    policy: PolicySection
    eval: EvalConfig
    resources: Mapping[str, StageResources]
    overrides: tuple[str, ...] = ()
    sharding: ShardingConfig = ShardingConfig()
    # The keys of FITTED that neither the file nor --set names: the runner fits them to
    # the data it opens (collage.experiment.fitted). Not part of the config's identity.
    unset: frozenset[str] = frozenset()

    @property
    def target_tasks(self) -> tuple[str, ...]:
        """Target task names, as the runner reports them."""
        if self.data.metaworld is not None:
            return self.data.metaworld.target_tasks
        assert self.data.files is not None
        return tuple(target_name(e.path) for e in self.data.files.targets)

    @property
    def target_demos(self) -> int:
        """Demonstrations per target task (D_target's size)."""
        if self.data.metaworld is not None:
            return self.data.metaworld.target_demos
        assert self.data.files is not None
        return self.data.files.target_demos

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able values (for comparing runs and for the report)."""
        out = plain(self)
        for k in ("text", "path", "overrides", "unset"):
            out.pop(k)
        if self.data.files is not None:
            for key in ("prior", "targets"):
                out["data"]["files"][key] = [e.as_written() for e in getattr(self.data.files, key)]
        return out

    def digest(self) -> str:
        blob = json.dumps(self.to_dict(), sort_keys=True).encode()
        return hashlib.blake2b(blob, digest_size=8).hexdigest()


def target_name(path: str) -> str:
    name = Path(path).name
    for suffix in (".hdf5", ".h5"):
        name = name.removesuffix(suffix)
    return name.removesuffix("_demo")


# Stage kinds with a [resources.<kind>] table. Generation and rollouts take their threads
# from [run].workers (their own simulator processes).
RESOURCE_KINDS = (
    "generate",
    "fit",
    "embed",
    "segment",
    "retrieve",
    "reference",
    "train",
    "evaluate",
    "preview",
)
_FIXED_THREADS = ("generate", "evaluate")

# Defaults that depend on the data: left unset, a run on user files fits them to what its
# datasets carry (collage.experiment.fitted); set, they are checked as written.
FITTED = ("run.fuse", "run.methods", "policy.model.obs_keys")


def _unset(raw: Mapping[str, Any]) -> frozenset[str]:
    """The keys of FITTED that a parsed config (overrides applied) does not name."""
    out = set()
    for dotted in FITTED:
        table: Any = raw
        *parents, key = dotted.split(".")
        for name in parents:
            table = table.get(name, {}) if isinstance(table, dict) else {}
        if not isinstance(table, dict) or key not in table:
            out.add(dotted)
    return frozenset(out)


_SECTIONS = (
    "run",
    "data",
    "features",
    "segment",
    "retrieval",
    "weighting",
    "policy",
    "eval",
    "resources",
)


def parse_config(
    text: str,
    path: str = "<config>",
    *,
    check_paths: bool = True,
    overrides: Sequence[str] = (),
) -> ExperimentConfig:
    """Parse and validate a TOML experiment config (no work, no heavy imports).

    `overrides` are `--set TABLE.KEY=VALUE` items applied before validation. With
    `check_paths`, every dataset path in `[data]` must exist.
    """
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise UserError(f"{path}: not valid TOML ({err})") from None
    apply_overrides(raw, overrides)
    unknown = sorted(set(raw) - set(_SECTIONS))
    if unknown:
        raise UserError(f"{path}: unknown section [{unknown[0]}] (known: {', '.join(_SECTIONS)})")
    run = validate(RunConfig, raw.get("run", {}), f"{path}: [run]")
    data = _parse_data(raw.get("data"), path, check_paths)
    features, sharding = _parse_features(raw.get("features", {}), path, run.device)
    segment = validate(SegmentSection, raw.get("segment", {}), f"{path}: [segment]")
    retrieval = validate(RetrievalOptions, raw.get("retrieval", {}), f"{path}: [retrieval]")
    weighting = _parse_weighting(raw.get("weighting", {}), path)
    policy = _parse_policy(raw.get("policy", {}), path)
    check_policy_memory(f"{path}: [policy.train]", policy.model, policy.train.batch_size)
    check_policy_memory(f"{path}: [weighting]", policy.model, weighting.batch_size)
    default_env = "metaworld" if data.source == "metaworld" else "none"
    evaluation = validate(
        EvalConfig, {"env": default_env, **_table(raw, "eval", path)}, f"{path}: [eval]"
    )
    if evaluation.env == "libero" and (data.source != "files" or evaluation.suite is None):
        raise UserError(
            f"{path}: [eval]: env = 'libero' needs [data].source = 'files' (your LIBERO "
            "datasets) and [eval].suite (e.g. 'libero_10')"
        )
    if evaluation.at_steps and max(evaluation.at_steps) > policy.train.steps:
        raise UserError(
            f"{path}: [eval].at_steps: {max(evaluation.at_steps)} is beyond [policy.train]."
            f"steps = {policy.train.steps} (a curve's points are checkpoints of that training)"
        )
    if evaluation.offline_folds is not None:
        _check_folds(evaluation, data, path)
    if evaluation.at_steps and evaluation.env == "none":
        raise UserError(f"{path}: [eval].at_steps: needs rollouts; [eval].env is 'none'")
    if evaluation.env == "metaworld" and data.source != "metaworld":
        raise UserError(
            f"{path}: [eval].env: 'metaworld' rollouts need [data].source = 'metaworld' (the "
            "target tasks must be Meta-World tasks); use env = 'none' to train without "
            "evaluating"
        )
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
        resources=_parse_resources(raw.get("resources", {}), path),
        overrides=tuple(overrides),
        sharding=sharding,
        unset=_unset(raw),
    )


def _check_folds(evaluation: EvalConfig, data: DataConfig, path: str) -> None:
    """[eval].offline_folds bounds folds that run: at most one per target demonstration."""
    section = data.metaworld if data.metaworld is not None else data.files
    assert section is not None
    demos = section.target_demos
    where = f"{path}: [eval].offline_folds"
    if not evaluation.offline_on:
        raise UserError(f"{where}: set only with the offline evaluation on ([eval].offline)")
    if evaluation.offline_folds is not None and evaluation.offline_folds > demos:
        raise UserError(
            f"{where}: {evaluation.offline_folds} is more than [data].target_demos = {demos} "
            "(each fold holds out one target demonstration)"
        )


def load_config(
    path: str | Path, *, check_paths: bool = True, overrides: Sequence[str] = ()
) -> ExperimentConfig:
    """Read and validate the TOML file at `path`."""
    p = Path(path)
    if not p.is_file():
        raise UserError(f"{p}: config file not found")
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise UserError(f"{p}: cannot read ({err})") from None
    return parse_config(text, str(p), check_paths=check_paths, overrides=overrides)


def _table(raw: Mapping[str, Any], name: str, path: str) -> dict[str, Any]:
    table = raw.get(name, {})
    if not isinstance(table, dict):
        raise UserError(f"{path}: [{name}]: expected a table, got {table!r}")
    return table


def _refuse(table: Mapping[str, Any], keys: Mapping[str, str], where: str) -> None:
    """Keys of a shared config type that an experiment sets elsewhere."""
    for key, instead in keys.items():
        if key in table:
            raise UserError(f"{where}.{key}: set by {instead} in an experiment config")


def _parse_weighting(table: Any, path: str) -> ReferenceConfig:
    where = f"{path}: [weighting]"
    if not isinstance(table, dict):
        raise UserError(f"{where}: expected a table, got {table!r}")
    # Each reference policy is a stage of its own; the executor runs them in parallel.
    _refuse(
        table,
        {
            "workers": "the executor ([run].executor, [run].cpus)",
            "threads_per_worker": "[resources.reference].threads",
        },
        where,
    )
    return validate(ReferenceConfig, table, where)


def _parse_policy(table: Any, path: str) -> PolicySection:
    where = f"{path}: [policy]"
    if not isinstance(table, dict):
        raise UserError(f"{where}: expected a table, got {table!r}")
    profile = table.get("profile", "cpu")
    model = table.get("model", {})
    train = table.get("train", {})
    for name, sub in (("model", model), ("train", train)):
        if not isinstance(sub, dict):
            raise UserError(f"{where}.{name}: expected a table, got {sub!r}")
    _refuse(
        train,
        {
            "seed": "[run].seeds",
            "device": "[run].device",
            "num_threads": "[resources.train].threads",
        },
        f"{where}.train",
    )
    doc = {
        **table,
        "profile": profile,
        "model": {**PROFILES.get(profile, {}), **model},
        "optim": table.get("optim", {}),
        "train": train,
    }
    return validate(PolicySection, doc, where)


def _parse_data(table: Any, path: str, check_paths: bool) -> DataConfig:
    where = f"{path}: [data]"
    if not isinstance(table, dict):
        raise UserError(f"{where}: missing section (set source = 'metaworld' or 'files')")
    rest = dict(table)
    source = rest.pop("source", None)
    if source not in DATA_SOURCES:
        raise UserError(f"{where}.source: must be one of {', '.join(DATA_SOURCES)}, got {source!r}")
    if source == "metaworld":
        return DataConfig(source=source, metaworld=validate(MetaWorldDataConfig, rest, where))
    files = validate(FilesDataConfig, rest, where)
    if check_paths:
        base = Path(path).parent if path != "<config>" else Path.cwd()
        for key in ("prior", "targets"):
            for i, entry in enumerate(getattr(files, key)):
                full = Path(entry.path).expanduser()
                full = full if full.is_absolute() else base / full
                if not full.exists():
                    raise UserError(
                        f"{where}.{key}[{i}]: dataset {entry.path!r} does not "
                        "exist (set the path to your copy of the files)"
                    )
    names = [target_name(e.path) for e in files.targets]
    if len(set(names)) != len(names):
        raise UserError(f"{where}.targets: two targets share a file name")
    try:
        _check_relevant(files.relevant, names)
    except ValueError as err:
        raise UserError(f"{where}.{err}") from None
    return DataConfig(source=source, files=files)


def _sub_tables(
    table: Any, known: Sequence[str], path: str, section: str, what: str
) -> dict[str, dict[str, Any]]:
    """The `[section.<name>]` tables of a config, one per known name ({} when absent)."""
    if not isinstance(table, dict):
        raise UserError(f"{path}: [{section}]: expected a table of [{section}.<{what}>]")
    unknown = sorted(set(table) - set(known))
    if unknown:
        raise UserError(
            f"{path}: [{section}]: unknown {what} {unknown[0]!r} (known: {', '.join(known)})"
        )
    out = {}
    for name in known:
        sub = table.get(name, {})
        if not isinstance(sub, dict):
            raise UserError(f"{path}: [{section}.{name}]: expected a table, got {sub!r}")
        out[name] = sub
    return out


def _parse_features(
    table: Any, path: str, run_device: str
) -> tuple[dict[str, EncoderConfig], ShardingConfig]:
    """Every modality's encoder, its options checked against the encoder's Config (its
    device defaults to [run].device), and [features]' own keys."""
    from collage.features.registry import encoder_class

    if not isinstance(table, dict):
        raise UserError(f"{path}: [features]: expected a table of [features.<modality>]")
    own = {k: v for k, v in table.items() if k not in MODALITIES and not isinstance(v, dict)}
    sharding = validate(ShardingConfig, own, f"{path}: [features]")
    out: dict[str, EncoderConfig] = {}
    tables = {k: v for k, v in table.items() if k not in own}
    for name, sub in _sub_tables(tables, list(MODALITIES), path, "features", "modality").items():
        modality = MODALITIES[name]
        at = f"{path}: [features.{name}]"
        fixed = {k: v for k, v in sub.items() if k in ("encoder", "cameras", "device")}
        options = {k: v for k, v in sub.items() if k not in fixed}
        keys = validate(_EncoderKeys, fixed, at)
        encoder = keys.encoder or modality.encoder
        try:
            cls = encoder_class(modality.family, encoder)
        except UserError as err:
            raise UserError(f"{at}.encoder: {err}") from None
        cls.config_from_options(where=at, **options)  # every option checked now
        out[name] = EncoderConfig(encoder, keys.cameras, options, keys.device or run_device)
    return out, sharding


def _parse_resources(table: Any, path: str) -> dict[str, StageResources]:
    out = {}
    for kind, sub in _sub_tables(table, RESOURCE_KINDS, path, "resources", "stage").items():
        at = f"{path}: [resources.{kind}]"
        if kind in _FIXED_THREADS:
            _refuse(sub, {"threads": "[run].workers (its simulator processes)"}, at)
        out[kind] = validate(StageResources, sub, at)
    return out


def resolve_path(config: ExperimentConfig, p: str) -> Path:
    """A path from the config, relative to the config file's folder."""
    full = Path(p).expanduser()
    if full.is_absolute() or config.path == "<config>":
        return full
    return Path(config.path).parent / full
