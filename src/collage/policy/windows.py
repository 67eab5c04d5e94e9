"""Training windows: episodes preloaded into flat frame arrays, gathered into batches.

A window is anchored at frame t of an episode: observations s_{t-h+1..t} and actions
a_{t..t+h'-1}, with indices clamped to the episode, so the first observation and the last
action repeat at the edges (the same padding the rollout policy applies at an episode's
start). Retrieved sets are datasets whose episodes are the retrieved windows, padded by
retrieval with `pad_before` frames of context and `pad_after` frames of future actions
(episode attrs); those are anchored on the matched frames only (see `anchor_range`).
Pixels are loaded once, as uint8, resized to the configured size; frozen visual features
(`collage.policy.frozen`) are loaded once as float32 vectors per frame; batches are numpy
fancy-indexing into those arrays.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from collage.data.episode import Dataset, Episode
from collage.data.frames import resize_frames
from collage.errors import UserError

if TYPE_CHECKING:
    from collage.policy.frozen import FeatureIndex

log = logging.getLogger(__name__)

TextEncoder = Callable[[list[str]], np.ndarray]


def episode_lowdim(ep: Episode, keys: Sequence[str], where: str) -> np.ndarray:
    """Concatenate the named low-dim observations of an episode: [T, D] float32."""
    parts = []
    for key in keys:
        if key == "ee_pos":
            arr = ep.ee_pos
        elif key in ep.low_dim:
            arr = ep.low_dim[key]
        else:
            raise UserError(
                f"{where}: episode {ep.key!r} has no low-dim observation {key!r} "
                f"(has: ee_pos, {', '.join(sorted(ep.low_dim)) or 'nothing else'})"
            )
        arr = np.asarray(arr, dtype=np.float32)
        parts.append(arr.reshape(arr.shape[0], -1))
    if not parts:
        return np.zeros((len(ep), 0), np.float32)
    return np.concatenate(parts, axis=1)


def anchor_range(ep: Episode) -> tuple[int, int]:
    """Frames [lo, hi) of an episode that anchor training windows.

    A retrieved window (attrs pad_before / pad_after, written by retrieval's materialise)
    carries real prior frames as context before its match and actions after it; windows
    are anchored on the match itself and read that padding as history and future actions.
    A whole episode anchors at every frame.
    """
    t = len(ep)
    before = int(ep.attrs.get("pad_before", 0) or 0)
    after = int(ep.attrs.get("pad_after", 0) or 0)
    lo, hi = min(max(before, 0), t), max(t - max(after, 0), 0)
    return (lo, hi) if lo < hi else (0, t)


@dataclass
class FrameStore:
    """Episodes of one or more datasets as flat arrays.

    low_dim [N, D] float32, actions [N, A] float32, images {cam: [N, S, S, 3] uint8},
    features [N, F] float32 (frozen visual vectors) or None; per episode: start/end
    (global frame offsets, end exclusive), anchor_start/anchor_end (the frames windows are
    anchored at), source (index of the dataset it came from) and instruction (index into
    `instructions`).
    """

    low_dim: np.ndarray
    actions: np.ndarray
    images: dict[str, np.ndarray]
    ep_start: np.ndarray
    ep_end: np.ndarray
    anchor_start: np.ndarray
    anchor_end: np.ndarray
    ep_source: np.ndarray
    ep_instruction: np.ndarray
    instructions: list[str]
    frame_episode: np.ndarray
    features: np.ndarray | None = None

    @property
    def n_frames(self) -> int:
        return int(self.actions.shape[0])

    def select(self, episodes: Sequence[int]) -> FrameStore:
        """A store of only these episodes, in this order (instructions keep their indices,
        so text embeddings made for this store serve the selection too)."""
        rows = [np.arange(self.ep_start[e], self.ep_end[e]) for e in episodes]
        idx = np.concatenate(rows) if rows else np.zeros(0, np.int64)
        lengths = np.asarray([len(r) for r in rows], np.int64)
        start = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
        ep = np.asarray(episodes, np.int64)
        shift = start - self.ep_start[ep]
        return FrameStore(
            low_dim=self.low_dim[idx],
            actions=self.actions[idx],
            images={cam: v[idx] for cam, v in self.images.items()},
            ep_start=start,
            ep_end=start + lengths,
            anchor_start=self.anchor_start[ep] + shift,
            anchor_end=self.anchor_end[ep] + shift,
            ep_source=self.ep_source[ep],
            ep_instruction=self.ep_instruction[ep],
            instructions=list(self.instructions),
            frame_episode=np.repeat(np.arange(len(ep)), lengths),
            features=None if self.features is None else self.features[idx],
        )

    def frames_of_sources(self, sources: Sequence[int]) -> np.ndarray:
        """Global indices of every window anchor of the given datasets."""
        mask = np.isin(self.ep_source, np.asarray(sources, dtype=np.int64))
        pairs = zip(self.anchor_start[mask], self.anchor_end[mask], strict=True)
        idx = [np.arange(s, e) for s, e in pairs]
        return np.concatenate(idx) if idx else np.zeros(0, np.int64)


def _camera_frames(ep: Episode, cam: str, image_size: int, where: str) -> np.ndarray:
    c = ep.cameras.get(cam)
    if c is None or c.rgb is None:
        raise UserError(
            f"{where}: episode {ep.key!r} has no RGB camera {cam!r} "
            f"(has: {', '.join(sorted(ep.cameras)) or 'none'})"
        )
    return resize_frames(np.asarray(c.rgb[slice(None)], dtype=np.uint8), image_size)


def _one_size(cam: str, chunks: Sequence[np.ndarray]) -> np.ndarray:
    shapes = {c.shape[1:] for c in chunks}
    if len(shapes) > 1:
        raise UserError(
            f"camera {cam!r}: frames of different sizes {sorted(shapes)}; set "
            "model.image_size to resize them to one"
        )
    return np.concatenate(chunks)


def build_store(
    datasets: Sequence[Dataset],
    obs_keys: Sequence[str],
    cameras: Sequence[str],
    image_size: int,
    *,
    progress: bool = True,
    features: FeatureIndex | None = None,
) -> FrameStore:
    """Load every episode of `datasets` (low-dim, actions, the named cameras' RGB and, with
    `features`, each frame's frozen visual vector)."""
    from collage.progress import bar as progress_bar

    lows: list[np.ndarray] = []
    acts: list[np.ndarray] = []
    imgs: dict[str, list[np.ndarray]] = {c: [] for c in cameras}
    feats: list[np.ndarray] = []
    starts, ends, a_starts, a_ends, sources, instr = [], [], [], [], [], []
    instructions: dict[str, int] = {}
    offset = 0
    action_dim: int | None = None
    total = sum(len(d) for d in datasets)
    bar = progress_bar(
        total=total, desc="loading episodes", unit="ep", disable=not progress or total < 50
    )
    for src, ds in enumerate(datasets):
        where = ds.path or f"dataset {src}"
        rows = features.for_dataset(ds, where) if features is not None else None
        for j, ep in enumerate(ds):
            t = len(ep)
            if t == 0:
                bar.update(1)
                continue
            a = np.asarray(ep.actions, np.float32).reshape(t, -1)
            if action_dim is None:
                action_dim = a.shape[1]
            elif a.shape[1] != action_dim:
                raise UserError(
                    f"{where}: episode {ep.key!r} has {a.shape[1]}-d actions, others have "
                    f"{action_dim}"
                )
            acts.append(a)
            lows.append(episode_lowdim(ep, obs_keys, where))
            for cam in cameras:
                imgs[cam].append(_camera_frames(ep, cam, image_size, where))
            if rows is not None:
                feats.append(rows(j, ep))
            lo, hi = anchor_range(ep)
            starts.append(offset)
            ends.append(offset + t)
            a_starts.append(offset + lo)
            a_ends.append(offset + hi)
            offset += t
            sources.append(src)
            instr.append(instructions.setdefault(ep.instruction, len(instructions)))
            bar.update(1)
    bar.close()
    if not acts:
        raise UserError("no episodes with frames in " + ", ".join(d.path or "?" for d in datasets))
    images = {cam: _one_size(cam, chunks) for cam, chunks in imgs.items()}
    ep_start = np.asarray(starts, np.int64)
    ep_end = np.asarray(ends, np.int64)
    frame_episode = np.repeat(np.arange(len(starts)), ep_end - ep_start)
    return FrameStore(
        low_dim=np.concatenate(lows),
        actions=np.concatenate(acts),
        images=images,
        ep_start=ep_start,
        ep_end=ep_end,
        anchor_start=np.asarray(a_starts, np.int64),
        anchor_end=np.asarray(a_ends, np.int64),
        ep_source=np.asarray(sources, np.int64),
        ep_instruction=np.asarray(instr, np.int64),
        instructions=list(instructions),
        frame_episode=frame_episode,
        features=np.concatenate(feats) if features is not None else None,
    )


@dataclass
class Normalizer:
    """Observation standardisation and action scaling to [-1, 1], from training data.

    Frozen visual vectors are centred per dimension and divided by one scale (their RMS
    about the mean), not standardised per dimension: encoder features have many nearly
    constant dimensions, which per-dimension scaling would blow up.
    """

    obs_mean: np.ndarray
    obs_std: np.ndarray
    act_low: np.ndarray
    act_high: np.ndarray
    feat_mean: np.ndarray | None = None
    feat_scale: float = 1.0

    @classmethod
    def fit(
        cls, low_dim: np.ndarray, actions: np.ndarray, features: np.ndarray | None = None
    ) -> Normalizer:
        feat_mean, feat_scale = None, 1.0
        if features is not None:
            feat_mean = features.mean(0, dtype=np.float64)
            rms = float(np.sqrt(np.mean((features - feat_mean) ** 2))) if len(features) else 0.0
            feat_mean, feat_scale = feat_mean.astype(np.float32), max(rms, 1e-6)
        std = low_dim.std(0) if len(low_dim) else np.zeros(low_dim.shape[1], np.float32)
        low = actions.min(0)
        high = actions.max(0)
        # A constant dimension keeps unit scale instead of dividing by zero.
        flat = (high - low) < 1e-6
        low = np.where(flat, low - 1.0, low)
        high = np.where(flat, high + 1.0, high)
        return cls(
            obs_mean=low_dim.mean(0).astype(np.float32),
            obs_std=np.maximum(std, 1e-3).astype(np.float32),
            act_low=low.astype(np.float32),
            act_high=high.astype(np.float32),
            feat_mean=feat_mean,
            feat_scale=feat_scale,
        )

    def feats(self, x: np.ndarray) -> np.ndarray:
        assert self.feat_mean is not None, "normaliser fitted without features"
        return ((x - self.feat_mean) / np.float32(self.feat_scale)).astype(np.float32)

    def obs(self, x: np.ndarray) -> np.ndarray:
        return ((x - self.obs_mean) / self.obs_std).astype(np.float32)

    def act(self, a: np.ndarray) -> np.ndarray:
        return (2.0 * (a - self.act_low) / (self.act_high - self.act_low) - 1.0).astype(np.float32)

    def unact(self, a: np.ndarray) -> np.ndarray:
        return ((a + 1.0) * 0.5 * (self.act_high - self.act_low) + self.act_low).astype(np.float32)

    def act_log_det(self) -> float:
        """log |d act(a) / da| per step: converts normalised log-densities to raw actions."""
        return float(np.sum(np.log(2.0 / (self.act_high - self.act_low))))

    def to_dict(self) -> dict[str, Any]:
        keys = ("obs_mean", "obs_std", "act_low", "act_high")
        out: dict[str, Any] = {k: getattr(self, k).tolist() for k in keys}
        if self.feat_mean is not None:
            out.update(feat_mean=self.feat_mean.tolist(), feat_scale=self.feat_scale)
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Normalizer:
        arrays = {k: np.asarray(v, np.float32) for k, v in d.items() if k != "feat_scale"}
        return cls(**arrays, feat_scale=float(d.get("feat_scale", 1.0)))


@dataclass
class Batch:
    """Normalised numpy batch: low_dim [B, h, D], images {cam: [B, h, S, S, 3]}, text
    [B, E], actions [B, h', A], features [B, h, F] or None."""

    low_dim: np.ndarray
    images: dict[str, np.ndarray]
    text: np.ndarray
    actions: np.ndarray
    features: np.ndarray | None = None


class WindowSource:
    """A FrameStore with normalised arrays and instruction embeddings, ready to batch."""

    def __init__(
        self,
        store: FrameStore,
        norm: Normalizer,
        text_embeddings: np.ndarray,
        frame_stack: int,
        action_chunk: int,
    ) -> None:
        if text_embeddings.shape[0] != len(store.instructions):
            raise ValueError("one text embedding per instruction is required")
        self.store = store
        self.norm = norm
        self.low_dim = norm.obs(store.low_dim)
        self.actions = norm.act(store.actions)
        self.text = np.asarray(text_embeddings, np.float32)
        self.obs_offsets = np.arange(-frame_stack + 1, 1)
        self.act_offsets = np.arange(action_chunk)

    def gather(self, anchors: np.ndarray) -> Batch:
        st = self.store
        ep = st.frame_episode[anchors]
        obs_idx = np.maximum(anchors[:, None] + self.obs_offsets, st.ep_start[ep][:, None])
        act_idx = np.minimum(anchors[:, None] + self.act_offsets, st.ep_end[ep][:, None] - 1)
        return Batch(
            low_dim=self.low_dim[obs_idx],
            images={cam: arr[obs_idx] for cam, arr in st.images.items()},
            text=self.text[st.ep_instruction[ep]],
            actions=self.actions[act_idx],
            # Normalised per batch: a second, normalised copy of every vector would double
            # the largest array of the run.
            features=None if st.features is None else self.norm.feats(st.features[obs_idx]),
        )


def encode_instructions(texts: list[str], encoder: TextEncoder, dim: int) -> np.ndarray:
    """Embed instructions with `encoder`, checking the width the model expects."""
    emb = np.asarray(encoder(list(texts)), dtype=np.float32)
    if emb.shape != (len(texts), dim):
        raise UserError(
            f"text encoder: returned shape {emb.shape} for {len(texts)} instructions; the "
            f"model expects width {dim} (model.text_dim)"
        )
    return emb
