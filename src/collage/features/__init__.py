"""Feature modalities (visual, motion, shape, language, and the BR/FR baselines) and the
crash-safe embedding store. See docs/features.md."""

from collage.features.base import Encoder
from collage.features.registry import (
    DEFAULTS,
    FAMILIES,
    EncoderInfo,
    get_encoder,
    list_encoders,
    load_encoder,
    register_encoder,
)
from collage.features.store import embed_dataset, load_embeddings, read_meta, store_dir
from collage.features.trainable import TrainableEncoder
from collage.features.types import FrameEmbeddings

__all__ = [
    "DEFAULTS",
    "FAMILIES",
    "Encoder",
    "EncoderInfo",
    "FrameEmbeddings",
    "TrainableEncoder",
    "embed_dataset",
    "get_encoder",
    "list_encoders",
    "load_embeddings",
    "load_encoder",
    "read_meta",
    "register_encoder",
    "store_dir",
]
