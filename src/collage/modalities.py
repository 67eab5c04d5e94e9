"""The registry of retrieval modalities: the one place a modality is declared.

A modality is a way to decide which prior data resembles the target: which encoder
family of `collage.features` embeds the data (and its offline default encoder), which
retrieval kind of `collage.retrieval.kinds` finds matches, and what each episode must
carry for it to work. The paper's four (visual, motion, shape, language) are fused by
COLLAGE and NA-Fusion; `br` and `fr` are the per-state baselines' embeddings; `random`
is the chance level (random prior windows; fuse it to check that the weights see noise).

Beside the modalities live what they are made of: the encoder families (each with its
default encoder and the episode streams its encoders read) and the needs (what an episode
must carry, each with its own check). Everything else reads these tables: the experiment
config's `[features.<name>]` sections and `[run].fuse`, the methods in
`collage.experiment.methods` (single-modality methods come from `Modality.method`), the
data checks and the stage graph, and the `--modality` choices of `collage embed` /
`collage retrieve`. Adding a modality is one `register_modality` (or one entry here)
plus its encoder class (docs/architecture.md, "Registries").
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from collage.data.episode import Episode

# The retrieval kinds a modality may name. Their behaviour is collage.retrieval.kinds'
# (which checks when it loads that it gives exactly these); the names are part of this
# vocabulary so that registering a modality checks its kind without importing a layer
# above (retrieval builds on features, which build on this module).
RETRIEVAL_KIND_NAMES = ("sdtw", "language", "state", "random")


@dataclass(frozen=True)
class Need:
    """Something an episode must carry for a modality to work: `text` says what (for the
    message when it does not), `check(episode, cameras, options)` looks, given the cameras
    the modality reads and its encoder's resolved options. Checked on the first episode of
    every dataset before any stage runs."""

    name: str
    text: str
    check: Callable[[Episode, Sequence[str], Mapping[str, Any]], bool]


def camera_streams(ep: Episode) -> str:
    """An episode's cameras and their image streams, for a message that a need is unmet."""
    if not ep.cameras:
        return "none"
    parts = []
    for name, cam in sorted(ep.cameras.items()):
        streams = [s for s in ("rgb", "depth", "segmentation") if getattr(cam, s) is not None]
        parts.append(f"{name}: {'+'.join(streams) or 'nothing'}")
    return "; ".join(parts)


def _cameras(ep: Episode, cameras: Sequence[str]) -> list[Any]:
    return [ep.cameras[c] for c in cameras if c in ep.cameras]


_NEEDS: dict[str, Need] = {
    n.name: n
    for n in (
        Need(
            "rgb",
            "a camera with RGB frames",
            lambda ep, cams, opts: any(c.rgb is not None for c in _cameras(ep, cams)),
        ),
        Need(
            "depth",
            "a camera with depth, segmentation masks and intrinsics",
            lambda ep, cams, opts: any(
                c.depth is not None and c.segmentation is not None and c.intrinsics is not None
                for c in _cameras(ep, cams)
            ),
        ),
        Need(
            "instruction",
            "a language instruction",
            lambda ep, cams, opts: bool(ep.instruction.strip()),
        ),
        Need(
            "state",
            "actions and low-dimensional observations",
            lambda ep, cams, opts: len(ep.actions) > 0,
        ),
    )
}
NEEDS: Mapping[str, Need] = MappingProxyType(_NEEDS)


@dataclass(frozen=True)
class Family:
    """An encoder family of `collage.features` (the encoders' `family` attribute): its
    offline default encoder and the episode streams its encoders read (names of
    `collage.data.fingerprint.ALL_STREAMS`; an encoder may say more precisely)."""

    name: str
    encoder: str
    reads: tuple[str, ...]


_FAMILIES: dict[str, Family] = {
    f.name: f
    for f in (
        Family("visual", "efficientnet-lite0", ("rgb",)),
        Family("motion", "flow-ae", ("rgb",)),
        Family("shape", "pointnet2", ("depth", "segmentation", "intrinsics")),
        Family("language", "minilm", ("instruction",)),
        Family("state", "br-vae", ("ee_pos", "low_dim", "actions")),
    )
}
FAMILIES: Mapping[str, Family] = MappingProxyType(_FAMILIES)


@dataclass(frozen=True)
class Modality:
    name: str
    label: str
    family: str  # its encoder family (FAMILIES)
    encoder: str  # its default encoder (in the paper's four, the family's default)
    retrieval: str  # retrieval kind: sdtw | language | state
    needs: tuple[str, ...]  # NEEDS
    fused: bool  # one of the paper's four, fused by COLLAGE and NA-Fusion by default
    description: str
    # Trajectory-level language retrieval takes as many frames as this modality's set.
    budget_from: str | None = None
    # Non-empty: the description of its single-modality method (collage.experiment.methods
    # adds one, named like the modality: its retrieved set and the target, uniformly).
    method: str = ""

    def __post_init__(self) -> None:
        unknown = set(self.needs) - set(NEEDS)
        if unknown:
            raise ValueError(f"modality {self.name}: unknown needs {sorted(unknown)}")
        if self.family not in FAMILIES:
            raise ValueError(f"modality {self.name}: unknown encoder family {self.family!r}")


_ENTRIES = (
    Modality(
        "visual",
        "Visual",
        "visual",
        "efficientnet-lite0",
        "sdtw",
        ("rgb",),
        True,
        "per-frame image features (DINOv2 in the paper), S-DTW sub-trajectories",
        method="STRAP: S-DTW sub-trajectories, visual",
    ),
    Modality(
        "motion",
        "Motion",
        "motion",
        "flow-ae",
        "sdtw",
        ("rgb",),
        True,
        "optical flow through an autoencoder, S-DTW sub-trajectories",
        method="S-DTW sub-trajectories, optical flow",
    ),
    Modality(
        "shape",
        "Shape",
        "shape",
        "pointnet2",
        "sdtw",
        ("depth",),
        True,
        "point clouds from depth and masks through PointNet++, S-DTW sub-trajectories",
        method="S-DTW sub-trajectories, point clouds",
    ),
    Modality(
        "language",
        "Language",
        "language",
        "minilm",
        "language",
        ("instruction",),
        True,
        "instruction embeddings, whole demonstrations above a similarity threshold",
        budget_from="visual",
        method="trajectory level, instruction",
    ),
    Modality(
        "br",
        "BR",
        "state",
        "br-vae",
        "state",
        ("state",),
        False,
        "Behavior Retrieval: state-action VAE, nearest prior states",
        method="Behavior Retrieval: per-state, state-action VAE",
    ),
    Modality(
        "fr",
        "FR",
        "motion",
        "fr-vae",
        "state",
        ("rgb",),
        False,
        "FlowRetrieval: optical-flow VAE, nearest prior states",
        method="FlowRetrieval: per-state, optical-flow VAE",
    ),
    Modality(
        "random",
        "Random",
        "state",
        "frame-index",
        "random",
        ("state",),
        False,
        "random prior windows, as many and as long as S-DTW's per target segment: chance",
        method="random prior windows as long as the target's segments (the chance level)",
    ),
)

_MODALITIES: dict[str, Modality] = {m.name: m for m in _ENTRIES}
MODALITIES: Mapping[str, Modality] = MappingProxyType(_MODALITIES)
# The paper's four, in the order tables and weights list them (the default [run].fuse).
FUSED: tuple[str, ...] = tuple(m.name for m in _ENTRIES if m.fused)


class _FamilyDefaults(Mapping[str, str]):
    """Each encoder family's default encoder (a live view of FAMILIES)."""

    def __getitem__(self, family: str) -> str:
        return FAMILIES[family].encoder

    def __iter__(self) -> Any:
        return iter(FAMILIES)

    def __len__(self) -> int:
        return len(FAMILIES)


FAMILY_DEFAULTS: Mapping[str, str] = _FamilyDefaults()


# --- registration (docs/architecture.md, "Registries") ---------------------------------


def _add(table: dict[str, Any], entry: Any, what: str) -> None:
    if entry.name in table:
        raise ValueError(f"{what} {entry.name!r} is registered already")
    table[entry.name] = entry


def register_need(need: Need) -> Need:
    """Add a need modalities may name (before the modalities that name it)."""
    _add(_NEEDS, need, "need")
    return need


def register_family(family: Family) -> Family:
    """Add an encoder family; its encoder classes go to collage.features.register_encoder."""
    _add(_FAMILIES, family, "encoder family")
    return family


def register_modality(modality: Modality) -> Modality:
    """Add a modality: config sections, CLI choices, data checks, the graph and, with
    `method`, its single-modality method follow. Register it at import of a module every
    process of the run imports (the local and Ray executors' workers start fresh)."""
    if modality.retrieval not in RETRIEVAL_KIND_NAMES:
        raise ValueError(f"modality {modality.name}: unknown retrieval kind {modality.retrieval!r}")
    _add(_MODALITIES, modality, "modality")
    return modality


def unmet_need(
    name: str, ep: Episode, cameras: Sequence[str], options: Mapping[str, Any]
) -> Need | None:
    """The first need of modality `name` that episode `ep` does not meet (None: it serves
    the modality), given the cameras the modality reads and its encoder's options."""
    for need in MODALITIES[name].needs:
        if not NEEDS[need].check(ep, cameras, options):
            return NEEDS[need]
    return None
