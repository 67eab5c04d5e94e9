"""The mixture as one robomimic HDF5 file with per-frame sampling weights.

Written by the project's `write_robomimic` (demo_0..demo_{N-1} in the method's store
order), then per demo:

  data/demo_i/sampling_weight   [T] float64  p(t): the method's probability of anchor t
  data/demo_i.attrs             sampling_weight (Σ over the demo), anchor_start,
                                anchor_end, export_* (provenance)

robomimic's `SequenceDataset` with its default `pad_frame_stack=True, pad_seq_length=True`
has one sample per frame, demos in numeric order, so sample i is exported frame i: a
`WeightedRandomSampler` over the concatenated `sampling_weight` arrays reproduces the
method's draws exactly (docs/deploy.md). One file with per-frame weights is the
exact choice: robomimic ≥ 0.5's multi-dataset weights (`train.data = [{path, weight}]`)
are uniform over every sample of a file, padding frames included, so they cannot leave a
retrieved window's padding unanchored, and D_target, shared by every group, would have to
be copied into each group's file.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from collage.data.episode import Episode
from collage.data.hdf5_reader import read_env_args
from collage.data.robomimic_writer import write_robomimic
from collage.export.mixture import Mixture
from collage.export.provenance import EpisodeProvenance, ProvenanceBuilder

FILE_NAME = "mixture.hdf5"
WEIGHT_KEY = "sampling_weight"


def export_attrs(rec: EpisodeProvenance) -> dict[str, Any]:
    """The demo attrs that carry an episode's provenance and weight (None left out)."""
    out: dict[str, Any] = {
        WEIGHT_KEY: rec.weight,
        "anchor_start": rec.anchor_start,
        "anchor_end": rec.anchor_end,
        "export_dataset": rec.dataset,
        "export_dataset_path": rec.dataset_path,
        "export_episode_key": rec.episode_key,
        "export_source": rec.source,
        "export_source_episode": rec.source_episode,
        "export_span_start": rec.span_start,
        "export_span_end": rec.span_end,
        "export_modality": rec.modality,
        "export_cost": rec.cost,
        "export_rank": rec.rank,
        "export_target_episode": rec.target_episode,
        "export_seg_start": rec.seg_start,
        "export_seg_end": rec.seg_end,
    }
    return {k: v for k, v in out.items() if v is not None}


def _env_meta(mixture: Mixture) -> dict[str, Any] | None:
    target = mixture.datasets[0]
    if target.format == "robomimic-hdf5" and target.path and Path(target.path).is_file():
        return read_env_args(Path(target.path))
    return None


def write_robomimic_mixture(
    folder: Path, mixture: Mixture, prov: ProvenanceBuilder, episodes: Iterator[tuple[int, Episode]]
) -> Path:
    """Write `episodes` (index, episode in export order) into folder/mixture.hdf5."""
    path = folder / FILE_NAME

    def tagged() -> Iterator[Episode]:
        for i, ep in episodes:
            rec = prov.add(i, ep)
            yield dataclasses.replace(ep, attrs={**ep.attrs, **export_attrs(rec)})

    ee = mixture.datasets[0].meta.get("ee_pos")
    write_robomimic(
        path,
        tagged(),
        env_meta=_env_meta(mixture),
        ee_pos_source=ee if isinstance(ee, dict) else None,
    )
    with h5py.File(path, "r+") as f:
        for i, e in enumerate(mixture.episodes):
            f[f"data/demo_{i}"].create_dataset(
                WEIGHT_KEY, data=e.frame_weights(), track_times=False
            )
        f["data"].attrs["sampling"] = "per-frame sampling_weight; see collage_export.json"
    return path


def read_robomimic_weights(path: Path) -> tuple[np.ndarray, list[dict[str, Any]]]:
    """Per-frame weights (demo order) and each demo's attrs, from an exported file."""
    with h5py.File(path, "r") as f:
        demos = sorted(f["data"].keys(), key=lambda k: int(k.removeprefix("demo_")))
        weights = [np.asarray(f[f"data/{d}/{WEIGHT_KEY}"][:]) for d in demos]
        attrs = [
            {
                k: (v.decode() if isinstance(v, bytes) else v.item() if hasattr(v, "item") else v)
                for k, v in f[f"data/{d}"].attrs.items()
            }
            for d in demos
        ]
    return np.concatenate(weights), attrs
