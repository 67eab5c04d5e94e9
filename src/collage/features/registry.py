"""The encoder registry: (family, name) → encoder class.

A family is what an encoder embeds (visual, motion, shape, language, state; the class's
`family` attribute). Which encoder a retrieval modality uses by default is declared
in `collage.modalities`; the defaults are the offline encoders that work on a machine
with no model hub, and the paper's (dinov2, openai-ada-002, a PointNet++ checkpoint) are
selected by name.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

from collage.errors import UserError
from collage.features.base import Encoder
from collage.features.baselines import BehaviorRetrievalVAE, FlowRetrievalVAE
from collage.features.index import FrameIndexEncoder
from collage.features.language import MiniLMEncoder, OpenAIEncoder
from collage.features.motion import FlowAEEncoder
from collage.features.shape import PointNet2Encoder
from collage.features.trainable import TrainableEncoder, read_checkpoint
from collage.features.visual import Dinov2Encoder, EfficientNetLite0Encoder
from collage.modalities import FAMILIES, FAMILY_DEFAULTS

_CLASSES: tuple[type[Encoder], ...] = (
    EfficientNetLite0Encoder,
    Dinov2Encoder,
    FlowAEEncoder,
    FlowRetrievalVAE,
    PointNet2Encoder,
    MiniLMEncoder,
    OpenAIEncoder,
    BehaviorRetrievalVAE,
    FrameIndexEncoder,
)
_ENCODERS: dict[tuple[str, str], type[Encoder]] = {(c.family, c.name): c for c in _CLASSES}
ENCODERS = MappingProxyType(_ENCODERS)
DEFAULTS = FAMILY_DEFAULTS  # family -> its default encoder (collage.modalities.FAMILIES)


def register_encoder(cls: type[Encoder]) -> type[Encoder]:
    """Add an encoder class (usable as a decorator); its `family` names its family
    (collage.modalities.register_family for a new one)."""
    if cls.family not in FAMILIES:
        raise ValueError(f"encoder {cls.name}: unknown family {cls.family!r}")
    if (cls.family, cls.name) in _ENCODERS:
        raise ValueError(f"encoder {cls.family}/{cls.name} is registered already")
    _ENCODERS[(cls.family, cls.name)] = cls
    return cls


@dataclass(frozen=True)
class EncoderInfo:
    family: str
    name: str
    default: bool
    trainable: bool
    per_episode: bool
    summary: str


def list_encoders() -> list[EncoderInfo]:
    """Every registered encoder, family by family (defaults first)."""
    out = []
    for (family, name), cls in ENCODERS.items():
        doc = (cls.__doc__ or "").strip().splitlines()
        out.append(
            EncoderInfo(
                family,
                name,
                DEFAULTS[family] == name,
                bool(cls.trainable),
                bool(cls.per_episode),
                doc[0] if doc else "",
            )
        )
    order = {m: i for i, m in enumerate(FAMILIES)}
    return sorted(out, key=lambda e: (order[e.family], not e.default, e.name))


def encoder_class(family: str, name: str | None = None) -> type[Encoder]:
    """The class of encoder `name` of family `family` (None: the family's default)."""
    if family not in DEFAULTS:
        raise UserError(f"unknown encoder family {family!r} (known: {', '.join(FAMILIES)})")
    name = name or DEFAULTS[family]
    cls = ENCODERS.get((family, name))
    if cls is None:
        known = sorted(n for f, n in ENCODERS if f == family)
        raise UserError(f"{name!r} is not a {family} encoder (known: {', '.join(known)})")
    return cls


def get_encoder(
    family: str, name: str | None = None, *, device: str = "cpu", **config: Any
) -> Encoder:
    """Build an encoder of `family` on `device`; `name=None` gives the family's offline
    default."""
    enc = encoder_class(family, name).from_options(**config)
    return enc.to(device)


def load_encoder(path: str | os.PathLike[str], *, device: str = "cpu") -> TrainableEncoder:
    """A trained encoder saved with `TrainableEncoder.save`, on `device`."""
    payload = read_checkpoint(path)
    # the checkpoint's key says "modality" (files written before `family`); it holds a family
    cls = encoder_class(payload["modality"], payload["name"])
    assert issubclass(cls, TrainableEncoder)
    enc = cls.load(path)
    return enc.to(device)
