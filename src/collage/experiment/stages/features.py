"""Feature stages: fit the encoders that learn from the prior, embed datasets."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from collage.experiment.graph import Stage, keyed_unless_default, stage
from collage.experiment.stages.common import (
    EMBED_INFO,
    ENCODER_FILE,
    open_data,
    read_json,
    write_json,
)


@dataclass(frozen=True)
class _Encoding(Stage):
    """A modality's encoder: its family and registry name, options, cameras averaged, and
    the torch device it runs on ([features.<modality>].device; GPU and CPU floats differ,
    so a CUDA device is part of the key)."""

    modality: str
    family: str
    encoder: str
    options: Mapping[str, Any]
    cameras: tuple[str, ...]
    revision: int = 0  # the encoder's code revision (part of the key)
    device: str = keyed_unless_default("cpu")  # in the key unless "cpu" (keys as before)

    @property
    def camera_list(self) -> list[str] | None:
        return list(self.cameras) if self.cameras else None

    def make(self) -> Any:
        from collage.features import get_encoder

        return get_encoder(self.family, self.encoder, device=self.device, **dict(self.options))


@stage("fit", cost=5.0)
class FitEncoder(_Encoding):
    """Train a trainable encoder (flow AE, point-cloud AE, BR/FR VAE) on the prior."""

    def run(self, inputs: Mapping[str, Path], work: Path) -> None:
        enc = self.make()
        enc.fit(open_data(inputs["prior"]), cameras=self.camera_list)
        enc.save(work / ENCODER_FILE, overwrite=True)


@stage("embed", cost=3.0)
class Embed(_Encoding):
    """Every frame's vector (language: every episode's) into the store in this folder;
    a trainable encoder's weights come from its fit stage (input "encoder"). With
    `episodes`, one part of a sharded store ([features].shard_episodes): the store's
    blocks that begin in those episodes, which a join stage makes one store."""

    episodes: tuple[int, int] | None = keyed_unless_default(None)

    def run(self, inputs: Mapping[str, Path], work: Path) -> None:
        from collage.features import embed_dataset, load_encoder
        from collage.features.store import embed_part, read_meta, store_dir

        fitted = inputs.get("encoder")
        enc = (
            load_encoder(fitted / ENCODER_FILE, device=self.device)
            if fitted is not None
            else self.make()
        )
        dataset = open_data(inputs["data"])
        if self.episodes is not None:
            a, b = self.episodes
            part = embed_part(dataset, enc, work, (a, b), cameras=self.camera_list)
            meta = read_meta(part)
            write_json(
                work / EMBED_INFO,
                {
                    "folder": part.name,
                    "encoder_id": meta["encoder_id"],
                    "dim": meta["dim"],
                    "part": meta["part"],
                },
            )
            return
        emb = embed_dataset(dataset, enc, work, cameras=self.camera_list)
        folder = store_dir(work, dataset, enc, self.camera_list).name
        write_json(
            work / EMBED_INFO,
            {
                "folder": folder,
                "encoder_id": emb.encoder_id,
                "dim": emb.dim,
                "rows": len(emb.vectors),
            },
        )


@stage("join", cost=0.5)
class JoinEmbeddings(Stage):
    """The parts of a sharded store (inputs "part:000", "part:001", ... in episode order)
    as one store in this folder, the unsharded store's bytes (collage.features.store.
    join_parts): what retrieval and training read."""

    modality: str

    def run(self, inputs: Mapping[str, Path], work: Path) -> None:
        from collage.features.store import join_parts, read_meta

        parts = [
            inputs[n] / read_json(inputs[n] / EMBED_INFO)["folder"]
            for n in sorted(n for n in inputs if n.startswith("part:"))
        ]
        root = join_parts(parts, work)
        meta = read_meta(root)
        write_json(
            work / EMBED_INFO,
            {
                "folder": root.name,
                "encoder_id": meta["encoder_id"],
                "dim": meta["dim"],
                "rows": meta["n_rows"],
                "parts": len(parts),
            },
        )


def load_embedded(stage_dir: Path) -> Any:
    """The `FrameEmbeddings` an embed (or join) stage wrote."""
    from collage.features.store import load_embeddings

    info = read_json(stage_dir / EMBED_INFO)
    emb = load_embeddings(stage_dir / info["folder"])
    if emb is None:
        raise RuntimeError(f"{stage_dir}: embeddings missing (delete the folder to recompute)")
    return emb
