"""Offline evaluation: how well a trained policy explains demonstrations it never saw.

Without a simulator (a real robot's data), methods are compared on held-out target
demonstrations: each fold of the experiment trains on all target demonstrations but one
and scores that one here. Per window anchor t of the held-out demonstration (the same
windows training draws, edge frames repeated), with the policy's own normaliser:

- log-likelihood of the demonstrated actions in raw action units (the normalisation's
  Jacobian added, so policies with different normalisers compare): of the first action
  a_t ("step") and summed over the predicted chunk a_t..a_{t+h-1} ("chunk");
- action error: the squared error of the deterministic action (the most probable mode's
  mean, what rollouts execute) against the demonstrated one, in raw units, averaged over
  action dimensions, for the first action and over the chunk.

Each is the mean over the demonstration's anchors.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from collage.data.episode import Dataset

if TYPE_CHECKING:
    from collage.policy.frozen import FrozenFeatures


@dataclass(frozen=True)
class HeldOutScore:
    """Means over the anchors of one held-out demonstration (see the module docstring)."""

    log_likelihood: float
    log_likelihood_chunk: float
    mse: float
    mse_chunk: float
    anchors: int

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@torch.no_grad()
def score_held_out(
    checkpoint: str | Path,
    held_out: Dataset,
    *,
    features: FrozenFeatures | None = None,
    device: str = "cpu",
    batch_size: int = 256,
) -> HeldOutScore:
    """Score the policy in `checkpoint` (a checkpoint folder: final or snapshot) on
    `held_out`."""
    from collage.policy.checkpoint import load_checkpoint
    from collage.policy.gmm import gmm_log_prob, gmm_mode_mean
    from collage.policy.text import resolve_text_encoder
    from collage.policy.train import PolicySpec, make_source, to_torch
    from collage.policy.windows import build_store, encode_instructions

    ckpt = load_checkpoint(checkpoint)
    spec = PolicySpec.from_dict(ckpt.policy)
    model = spec.build_model().to(device)
    model.load_state_dict(ckpt.model)
    model.eval()
    cfg = spec.model
    index = features.open(cfg) if features is not None else None
    store = build_store(
        [held_out], cfg.obs_keys, cfg.cameras, cfg.image_size, progress=False, features=index
    )
    texts = list(store.instructions)
    unknown = [t for t in texts if t not in spec.instructions]
    known = {t: np.asarray(v, np.float32) for t, v in spec.instructions.items()}
    if unknown:  # an instruction the training never saw: embed it as rollouts would
        encoder = resolve_text_encoder(spec.text_encoder or "language")
        known |= dict(
            zip(unknown, encode_instructions(unknown, encoder, cfg.text_dim), strict=True)
        )
    emb = np.stack([known[t] for t in texts]) if texts else np.zeros((0, cfg.text_dim))
    source = make_source(store, spec.norm, emb.astype(np.float32), cfg)
    anchors = store.frames_of_sources([0])
    log_det = spec.norm.act_log_det()
    sums = np.zeros(4)
    dev = torch.device(device)
    for i in range(0, len(anchors), batch_size):
        low, imgs, text, acts, feats = to_torch(source.gather(anchors[i : i + batch_size]), dev)
        params = model(low, imgs, text, feats)
        ll = gmm_log_prob(params, acts).double().cpu().numpy() + log_det  # [B, h]
        pred = spec.norm.unact(gmm_mode_mean(params).cpu().numpy())
        true = spec.norm.unact(acts.cpu().numpy())
        err = ((pred.astype(np.float64) - true) ** 2).mean(-1)  # [B, h]
        sums += [ll[:, 0].sum(), ll.sum(1).sum(), err[:, 0].sum(), err.mean(1).sum()]
    n = max(1, len(anchors))
    return HeldOutScore(*(float(x / n) for x in sums), anchors=len(anchors))
