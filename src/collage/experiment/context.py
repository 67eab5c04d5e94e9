"""What the parts of `collage run` share: the config, its methods and retrieved sets, and
the user's datasets the checks opened (collage.experiment.checks, planner, collect)."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from collage.data.episode import Dataset, Episode
from collage.data.options import reader_options_for
from collage.experiment.config import DataEntry, ExperimentConfig, resolve_path
from collage.experiment.methods import METHODS, Method, RetrievedSet, retrieved_sets_for
from collage.modalities import MODALITIES, Need, unmet_need
from collage.settings import plain


@dataclass(frozen=True)
class LiberoTarget:
    """A target dataset's LIBERO task, its instruction and its frames' size."""

    task: str
    instruction: str
    image_size: int


@dataclass(frozen=True, eq=False)  # by identity: its dicts are not hashable
class Source:
    """One entry of `[data].prior` or `[data].targets`, resolved: where it is and how it is
    read (the `[data]` reader keys with the entry's own selection on top)."""

    key: str  # "prior" or "targets"
    index: int
    entry: DataEntry
    path: Path  # absolute, resolved
    reader: dict[str, Any]  # `open_dataset` keywords (JSON values)
    own: dict[str, Any]  # the part of `reader` the entry sets; {} for a plain path

    @property
    def where(self) -> str:
        """How messages name the entry: `[data].prior[0]`."""
        return f"[data].{self.key}[{self.index}]"

    @property
    def selects(self) -> bool:
        """Whether the entry leaves some of the data's episodes out."""
        return any(k in self.own for k in ("episodes", "tasks", "exclude_tasks"))


@dataclass
class RunContext:
    """One experiment config and what is derived from it once."""

    cfg: ExperimentConfig
    methods: list[Method] = field(init=False)
    sets: list[RetrievedSet] = field(init=False)
    prior: list[Source] = field(init=False)  # [data].prior's entries (user files)
    targets: list[Source] = field(init=False)  # [data].targets', one per target task
    opened: dict[str, Dataset] = field(default_factory=dict)  # user files, by Source.where
    libero: dict[str, LiberoTarget] = field(default_factory=dict)  # target task -> its task
    # What the run chose for the user (defaults fitted to the data, episodes left out):
    # lines the dry run and the run's summary print
    notes: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.methods = []
        self.sets = []
        self.refit(self.cfg)

    def refit(self, cfg: ExperimentConfig) -> None:
        """Take `cfg` (the config with defaults fitted to the data): its methods and sets
        follow, in the lists every part already holds."""
        self.cfg = cfg
        self.methods[:] = [METHODS[m] for m in cfg.run.methods]
        self.sets[:] = retrieved_sets_for(self.methods, cfg.run.fuse)
        files = self.cfg.data.files
        self.prior = self._sources("prior", files.prior) if files is not None else []
        self.targets = self._sources("targets", files.targets) if files is not None else []

    def _sources(self, key: str, entries: Sequence[DataEntry]) -> list[Source]:
        files = self.cfg.data.files
        base = reader_options_for(files)
        out = []
        for i, entry in enumerate(entries):
            fields = entry.reader_fields(base.cameras)
            options = dataclasses.replace(base, **fields)
            # the entry's keys as the options hold them (JSON), even one equal to a default
            own = {k: v for k, v in dataclasses.asdict(options).items() if k in fields}
            out.append(
                Source(
                    key,
                    i,
                    entry,
                    resolve_path(self.cfg, entry.path).resolve(),
                    options.overrides(),
                    plain(own),
                )
            )
        return out

    def modalities(self) -> list[str]:
        """Every modality some method's data comes from, in registry order."""
        used = {m for method in self.methods for m in method.modalities(self.cfg.run.fuse)}
        return [m for m in MODALITIES if m in used]

    def encoding(
        self, modality: str, encoder: str = "", options: Mapping[str, Any] | None = None
    ) -> dict[str, Any]:
        """A fit or embed stage's fields: the modality's encoder (or `encoder` with
        `options`), its options resolved to the whole config and its code revision, so a
        changed default or a revised encoder changes the stage's key."""
        from collage.features.registry import encoder_class

        enc = self.cfg.features[modality]
        cameras = enc.cameras
        mw = self.cfg.data.metaworld
        if not cameras and mw is not None and mw.camera:
            cameras = (mw.camera,)
        family = MODALITIES[modality].family
        name = encoder or enc.encoder
        cls = encoder_class(family, name)
        config = cls.config_from_options(**dict(enc.options if options is None else options))
        return {
            "modality": modality,
            "family": family,
            "encoder": name,
            "options": dataclasses.asdict(config),
            "cameras": tuple(cameras),
            "revision": cls.revision,
            "device": enc.device,
        }

    def unmet(self, modality: str, ep: Episode) -> Need | None:
        """The first need of `modality` that `ep` does not meet, reading the cameras
        `[features.<modality>].cameras` names (else all) with its resolved options."""
        cameras = self.cfg.features[modality].cameras or tuple(sorted(ep.cameras))
        return unmet_need(modality, ep, cameras, self.encoding(modality)["options"])

    def reader_options(self) -> dict[str, Any]:
        """The `[data]` reader keys as `open_dataset` keywords (JSON values: the data
        stage's key hashes them)."""
        files = self.cfg.data.files
        return reader_options_for(files).overrides() if files is not None else {}


class RunPart:
    """Base of the run's parts: the context's fields under the names their code uses."""

    def __init__(self, ctx: RunContext) -> None:
        self.ctx = ctx
        self.methods = ctx.methods
        self.sets = ctx.sets
        self.modalities = ctx.modalities
        self._encoding = ctx.encoding
        self._reader_options = ctx.reader_options
        self._opened = ctx.opened
        self._libero = ctx.libero

    @property
    def cfg(self) -> ExperimentConfig:
        """The run's config, with the defaults the checks fitted to the data."""
        return self.ctx.cfg
