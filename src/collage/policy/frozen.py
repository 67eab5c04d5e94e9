"""Frozen visual features: the policy's image token from per-frame encoder vectors.

A policy with `model.visual_features` reads, for each observation, the vector a visual
encoder of `collage.features` gives that frame, instead of running a ResNet on pixels.

- Training: the vectors come from completed embedding-store folders. `FrozenFeatures`
  holds only their paths, so it pickles to the processes stages run in. A dataset that
  was embedded whole (the target; the prior in multi-task mode) is found by its content
  fingerprint. A retrieved set is not embedded: its episodes are windows of prior
  episodes, so their vectors are looked up in the prior's store by the prior episode and
  frame range the window records, with the window's edge padding (`window_indices`).
- Rollouts: `live_encoder` rebuilds the same encoder from the registry name and options
  the checkpoint records (once per process) and checks its id, which covers the weights;
  `embed_frames` embeds rendered frames through the encoder's own `prepare` (the resize
  and normalisation the store used), averaging cameras as the store does.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from collage.data.episode import Camera, Dataset, Episode
from collage.errors import UserError
from collage.policy.config import ModelConfig

log = logging.getLogger(__name__)

RowsFn = Callable[[int, Episode], np.ndarray]


@dataclass(frozen=True)
class VisualSpec:
    """What a checkpoint records about its frozen visual features.

    encoder: the registry name (visual modality); options: its full configuration;
    encoder_id: `Encoder.id` (name, options and a hash of the weights); cameras: the
    cameras whose vectors were averaged; frame_size: (H, W) of the training frames, (0, 0)
    where they varied; dim: the vector width.
    """

    encoder: str
    options: dict[str, Any]
    encoder_id: str
    cameras: tuple[str, ...]
    frame_size: tuple[int, int]
    dim: int

    def to_dict(self) -> dict[str, Any]:
        return {
            "encoder": self.encoder,
            "options": dict(self.options),
            "encoder_id": self.encoder_id,
            "cameras": list(self.cameras),
            "frame_size": list(self.frame_size),
            "dim": self.dim,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> VisualSpec:
        return cls(
            encoder=str(d["encoder"]),
            options=dict(d["options"]),
            encoder_id=str(d["encoder_id"]),
            cameras=tuple(d["cameras"]),
            frame_size=(int(d["frame_size"][0]), int(d["frame_size"][1])),
            dim=int(d["dim"]),
        )


@dataclass(frozen=True)
class FrozenFeatures:
    """Embedding-store folders (outputs of `embed_dataset` / `collage embed`) to read.

    `target`: the target demonstrations' folder. `prior`: the prior's folder; retrieved
    windows find their vectors there, and a multi-task run reads it whole. Either may be
    "" when a run loads no dataset that needs it.
    """

    target: str = ""
    prior: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "target", str(self.target))
        object.__setattr__(self, "prior", str(self.prior))
        if not self.target and not self.prior:
            raise UserError("features: name at least one embedding-store folder (target, prior)")

    def folders(self) -> list[tuple[str, str]]:
        return [(role, p) for role, p in (("target", self.target), ("prior", self.prior)) if p]

    def identity(self) -> dict[str, Any]:
        """What the vectors depend on (encoder id, dataset fingerprint per store)."""
        return {
            role: {
                "encoder_id": s.meta["encoder_id"],
                "dataset_fingerprint": s.meta["dataset_fingerprint"],
            }
            for role, s in _open_stores(self).items()
        }

    def open(self, model: ModelConfig) -> FeatureIndex:
        """Check the stores against the model's visual encoder; an index to look vectors up."""
        return FeatureIndex(_open_stores(self), model)


@dataclass
class _Store:
    role: str
    folder: str
    meta: dict[str, Any]
    vectors: np.ndarray  # memory-mapped [rows, dim]
    offsets: np.ndarray
    keys: tuple[str, ...]
    index: dict[str, int] = field(default_factory=dict)

    def rows(self, i: int) -> np.ndarray:
        return self.vectors[int(self.offsets[i]) : int(self.offsets[i + 1])]

    def length(self, i: int) -> int:
        return int(self.offsets[i + 1] - self.offsets[i])


def _open_stores(features: FrozenFeatures) -> dict[str, _Store]:
    from collage.features.store import load_embeddings

    out = {}
    for role, folder in features.folders():
        p = Path(folder)
        if not (p / "meta.json").is_file():
            what = "no such folder" if not p.exists() else "not a completed embedding store"
            raise UserError(f"features.{role}: {folder}: {what} (no meta.json)")
        emb = load_embeddings(p)
        if emb is None:
            raise UserError(f"features.{role}: {folder}: not a completed embedding store")
        meta = json.loads((p / "meta.json").read_text())
        if emb.per_episode:
            raise UserError(
                f"features.{role}: {folder}: holds one vector per episode ({meta.get('modality')}"
                "), not per frame"
            )
        out[role] = _Store(
            role,
            folder,
            meta,
            emb.vectors,
            emb.offsets,
            emb.episode_keys,
            {k: i for i, k in enumerate(emb.episode_keys)},
        )
    return out


class FeatureIndex:
    """Open stores, checked against a model config; gives each episode's vectors.

    Holds memory maps: build it in the process that loads the data (it is not pickled).
    After loading, `spec()` is what the checkpoint records.
    """

    def __init__(self, stores: Mapping[str, _Store], model: ModelConfig) -> None:
        if not model.visual_features:
            raise UserError("features: given, but model.visual_features is not set")
        self.stores = dict(stores)
        want_config = model.visual_encoder_config()
        ids, cams = set(), set()
        for role, s in self.stores.items():
            enc = s.meta.get("encoder", {})
            if s.meta.get("modality") != "visual" or enc.get("name") != model.visual_features:
                raise UserError(
                    f"features.{role}: {s.folder}: vectors of encoder {enc.get('name')!r} "
                    f"({s.meta.get('modality')}), model.visual_features is "
                    f"{model.visual_features!r}"
                )
            if enc.get("config") != want_config:
                raise UserError(
                    f"features.{role}: {s.folder}: encoder options {enc.get('config')}, "
                    f"model.visual_options give {want_config}"
                )
            ids.add(s.meta["encoder_id"])
            cams.add(None if s.meta.get("cameras") is None else tuple(s.meta["cameras"]))
        if len(ids) > 1:
            raise UserError(f"features: the stores come from different encoders {sorted(ids)}")
        if len(cams) > 1:
            raise UserError(f"features: the stores read different cameras {sorted(map(str, cams))}")
        self.encoder = model.visual_features
        self.options = want_config
        self.encoder_id = ids.pop()
        self.dim = int(next(iter(self.stores.values())).meta["dim"])
        stored = cams.pop()
        if stored is not None and model.visual_cameras and tuple(model.visual_cameras) != stored:
            raise UserError(
                f"model.visual_cameras: {list(model.visual_cameras)}, the stores' vectors "
                f"average cameras {list(stored)}"
            )
        self._store_cameras = stored  # None: the store used every RGB camera of an episode
        self.cameras: tuple[str, ...] | None = stored or (tuple(model.visual_cameras) or None)
        self._sizes: set[tuple[int, int]] = set()

    # -- per dataset -------------------------------------------------------------

    def for_dataset(self, ds: Dataset, where: str) -> RowsFn:
        """A function (episode index, episode) → its vectors [len(episode), dim] float32."""
        whole = self._whole(ds)
        prior = self.stores.get("prior")

        def rows(j: int, ep: Episode) -> np.ndarray:
            self._check_cameras(ep, where)
            if whole is not None:
                return self._whole_rows(whole, j, ep, where)
            return self._window_rows(prior, ds, ep, where)

        return rows

    def _whole(self, ds: Dataset) -> _Store | None:
        """The store that embedded `ds` whole: it records the fingerprint of the streams a
        visual encoder reads, on its cameras (collage.features.store)."""
        from collage.modalities import FAMILIES

        for s in self.stores.values():
            if len(s.keys) != len(ds):
                continue
            cams = s.meta.get("cameras") or None
            if s.meta["dataset_fingerprint"] == ds.fingerprint_of(FAMILIES["visual"].reads, cams):
                return s
        return None

    def _whole_rows(self, s: _Store, j: int, ep: Episode, where: str) -> np.ndarray:
        if s.keys[j] != ep.key or s.length(j) != len(ep):
            raise UserError(
                f"{where}: episode {j} is {ep.key!r} with {len(ep)} frames; the store "
                f"{s.folder} has {s.keys[j]!r} with {s.length(j)} rows"
            )
        return np.array(s.rows(j), dtype=np.float32)

    def _window_rows(
        self, prior: _Store | None, ds: Dataset, ep: Episode, where: str
    ) -> np.ndarray:
        pad_before, pad_after = ep.attrs.get("pad_before"), ep.attrs.get("pad_after")
        if pad_before is None or pad_after is None:
            holders = ", ".join(f"{r} {s.folder}" for r, s in self.stores.items())
            raise UserError(
                f"{where}: episode {ep.key!r}: no embedding store given holds this dataset "
                f"(fingerprint {ds.fingerprint[:12]}; stores: {holders}), and it is not a "
                "retrieved window (no pad_before/pad_after attrs); embed it first"
            )
        if prior is None:
            raise UserError(
                f"{where}: episode {ep.key!r} is a retrieved window; its vectors are looked up "
                "in the prior's embedding store, which was not given (features.prior)"
            )
        key, start, end = _window_source(ep, where)
        i = prior.index.get(key)
        if i is None:
            raise UserError(
                f"{where}: retrieved window {ep.key!r} comes from prior episode {key!r}, "
                f"which the prior's store {prior.folder} does not hold (retrieved from "
                "another prior?)"
            )
        from collage.retrieval.materialize import window_indices

        t = prior.length(i)
        if not 0 <= start < end <= t:
            raise UserError(
                f"{where}: retrieved window {ep.key!r}: frames [{start}, {end}) lie outside "
                f"prior episode {key!r} of {t} frames in {prior.folder}"
            )
        idx = window_indices(start, end, t, int(pad_before), int(pad_after))
        if len(idx) != len(ep):
            raise UserError(
                f"{where}: retrieved window {ep.key!r} has {len(ep)} frames; its range "
                f"[{start}, {end}) of {key!r} with padding {pad_before}/{pad_after} gives "
                f"{len(idx)}"
            )
        return np.asarray(prior.vectors[int(prior.offsets[i]) + idx], dtype=np.float32)

    def _check_cameras(self, ep: Episode, where: str) -> None:
        from collage.features.base import select_cameras

        names = tuple(select_cameras(ep, self._store_cameras, ("rgb",)))
        if self.cameras is None:
            self.cameras = names
        elif self._store_cameras is None and names != self.cameras:
            raise UserError(
                f"{where}: episode {ep.key!r} has RGB cameras {list(names)}; the embedding "
                f"store averaged every RGB camera and other episodes have {list(self.cameras)}"
            )
        for c in self.cameras:
            res = ep.cameras[c].resolution
            if res is not None:
                self._sizes.add(res)

    def spec(self) -> VisualSpec:
        if self.cameras is None:
            raise RuntimeError("spec() before any episode was loaded")
        size = next(iter(self._sizes)) if len(self._sizes) == 1 else (0, 0)
        if len(self._sizes) > 1:
            log.warning(
                "visual features: training frames of several sizes %s; rollouts will "
                "not check the frame size",
                sorted(self._sizes),
            )
        return VisualSpec(
            self.encoder, dict(self.options), self.encoder_id, self.cameras, size, self.dim
        )


def _window_source(ep: Episode, where: str) -> tuple[str, int, int]:
    """(prior episode key, start, end) of a retrieved window, in the prior's frames.

    Materialisation records the match itself in attrs (prior_episode, prior_start,
    prior_end); older files carry only the provenance, whose episode key and range are the
    prior episode's own where the prior's episodes are whole (provenance start 0 and key
    = dataset key: one robomimic or Meta-World file).
    """
    a = ep.attrs
    prov = ep.provenance
    if "prior_episode" in a:
        key, start, end = str(a["prior_episode"]), int(a["prior_start"]), int(a["prior_end"])
        if prov is not None and prov.end is not None and prov.end - prov.start != end - start:
            raise UserError(
                f"{where}: retrieved window {ep.key!r}: attrs give frames [{start}, {end}), "
                f"its provenance [{prov.start}, {prov.end})"
            )
        return key, start, end
    if prov is None or prov.end is None:
        raise UserError(
            f"{where}: retrieved window {ep.key!r} records neither its prior episode "
            "(attrs prior_episode/prior_start/prior_end) nor a provenance range"
        )
    return prov.episode_key, int(prov.start), int(prov.end)


# --------------------------------------------------------------------------- rollouts

# One encoder per process and configuration: evaluation jobs unpickle a policy per job,
# but the encoder's weights are loaded once per worker.
_LIVE: dict[str, Any] = {}
_VERIFIED: dict[str, set[str]] = {}  # ids already checked against each built encoder


def live_encoder(spec: VisualSpec) -> Any:
    """The encoder `spec` names, built once per process; its id must match the checkpoint's."""
    from collage.features import get_encoder
    from collage.hashing import stable_hash

    key = stable_hash({"name": spec.encoder, "options": spec.options})
    enc = _LIVE.get(key)
    if enc is None:
        enc = get_encoder("visual", spec.encoder, **spec.options)
        _LIVE[key] = enc
    if spec.encoder_id not in _VERIFIED.setdefault(key, set()) and enc.id != spec.encoder_id:
        raise UserError(
            f"visual features: encoder {spec.encoder} here has id {enc.id}, the policy was "
            f"trained on vectors of {spec.encoder_id} (other weights installed?)"
        )
    _VERIFIED[key].add(spec.encoder_id)
    return enc


def embed_frames(
    spec: VisualSpec, frames: Mapping[str, np.ndarray], batch_size: int = 64
) -> np.ndarray:
    """Vectors [n, dim] of live frames {camera: [n, H, W, 3] uint8}, as the store computes them.

    Frames must be in the training data's orientation and colour order (the harness
    renders them so) and of its size, `spec.frame_size`.
    """
    missing = [c for c in spec.cameras if c not in frames]
    if missing:
        raise KeyError(f"observation lacks image/{missing[0]} (the visual features read it)")
    n = len(frames[spec.cameras[0]])
    cams = {}
    for c in spec.cameras:
        f = np.asarray(frames[c])
        if f.dtype != np.uint8 or f.ndim != 4 or f.shape[-1] != 3 or len(f) != n:
            raise ValueError(f"image/{c}: expected [{n}, H, W, 3] uint8, got {f.shape} {f.dtype}")
        if spec.frame_size != (0, 0) and f.shape[1:3] != spec.frame_size:
            h, w = spec.frame_size
            raise UserError(
                f"image/{c}: frames are {f.shape[1]}×{f.shape[2]}; the policy's visual "
                f"features were computed from {h}×{w} frames (render at that size)"
            )
        cams[c] = Camera(rgb=f)
    ep = Episode(
        key="live",
        instruction="",
        actions=np.zeros((n, 0), np.float32),
        ee_pos=np.zeros((n, 3), np.float32),
        cameras=cams,
    )
    return live_encoder(spec).encode_episode(ep, list(spec.cameras), batch_size=batch_size)


def frames_of(
    window: Sequence[Mapping[str, np.ndarray]], cameras: Sequence[str]
) -> dict[str, np.ndarray]:
    """{camera: [n, H, W, 3]} from a list of observations."""
    out = {}
    for c in cameras:
        k = f"image/{c}"
        if any(k not in o for o in window):
            raise KeyError(f"observation lacks {k!r} (the visual features read it)")
        out[c] = np.stack([np.asarray(o[k], np.uint8) for o in window])
    return out
