"""The registry of retrieval modalities: the one place a modality is declared.

A modality is a way to decide which prior data resembles the target: which encoder
family of `collage.features` embeds the data (and its offline default encoder), which
retrieval kind of `collage.retrieval.kinds` finds matches, and what each episode must
carry for it to work. The paper's four (visual, motion, shape, language) are fused by
COLLAGE and NA-Fusion; `br` and `fr` are the per-state baselines' embeddings.

Everything else reads this table: the experiment config's `[features.<name>]` sections
and `[run].fuse`, the methods in `collage.experiment.methods`, the stage graph, and the
`--modality` choices of `collage embed` / `collage retrieve`. Adding a modality is one
entry here plus its encoder class in `collage.features.registry` (docs/architecture.md).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

from collage.errors import UserError

# What an episode can be asked to carry (checked against the data before any work):
#   rgb          a camera with RGB frames
#   depth        a camera with depth, segmentation masks and intrinsics (point clouds)
#   instruction  a language instruction
#   state        actions and low-dimensional observations
NEEDS = ("rgb", "depth", "instruction", "state")


@dataclass(frozen=True)
class Modality:
    name: str
    label: str
    feature: str  # encoder family in collage.features (visual, motion, shape, language, state)
    encoder: str  # the offline default encoder of that family
    retrieval: str  # retrieval kind: sdtw | language | state
    needs: tuple[str, ...]
    fused: bool  # one of the paper's four, fused by COLLAGE and NA-Fusion by default
    description: str
    # Trajectory-level language retrieval takes as many frames as this modality's set.
    budget_from: str | None = None

    def __post_init__(self) -> None:
        unknown = set(self.needs) - set(NEEDS)
        if unknown:
            raise ValueError(f"modality {self.name}: unknown needs {sorted(unknown)}")


_ENTRIES = (
    Modality(
        "visual", "Visual", "visual", "efficientnet-lite0", "sdtw", ("rgb",), True,
        "per-frame image features (DINOv2 in the paper), S-DTW sub-trajectories",
    ),
    Modality(
        "motion", "Motion", "motion", "flow-ae", "sdtw", ("rgb",), True,
        "optical flow through an autoencoder, S-DTW sub-trajectories",
    ),
    Modality(
        "shape", "Shape", "shape", "pointnet2", "sdtw", ("depth",), True,
        "point clouds from depth and masks through PointNet++, S-DTW sub-trajectories",
    ),
    Modality(
        "language", "Language", "language", "minilm", "language", ("instruction",), True,
        "instruction embeddings, whole demonstrations above a similarity threshold",
        budget_from="visual",
    ),
    Modality(
        "br", "BR", "state", "br-vae", "state", ("state",), False,
        "Behavior Retrieval: state-action VAE, nearest prior states",
    ),
    Modality(
        "fr", "FR", "motion", "fr-vae", "state", ("rgb",), False,
        "FlowRetrieval: optical-flow VAE, nearest prior states",
    ),
)

MODALITIES: Mapping[str, Modality] = MappingProxyType({m.name: m for m in _ENTRIES})
# The paper's four, in the order tables and weights list them.
FUSED: tuple[str, ...] = tuple(m.name for m in _ENTRIES if m.fused)
# Each encoder family's default: the encoder of its first modality above.
FAMILY_DEFAULTS: Mapping[str, str] = MappingProxyType(
    {f: next(m.encoder for m in _ENTRIES if m.feature == f) for f in
     dict.fromkeys(m.feature for m in _ENTRIES)}
)


def get_modality(name: str) -> Modality:
    try:
        return MODALITIES[name]
    except KeyError:
        raise UserError(
            f"unknown modality {name!r} (known: {', '.join(MODALITIES)})"
        ) from None
