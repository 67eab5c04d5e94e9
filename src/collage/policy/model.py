"""The language-conditioned transformer-GMM policy (paper §3.3).

Tokens: one instruction token, `frame_stack` observation tokens (each fusing that step's
low-dim features, camera features and, with `visual_features`, an MLP of the frame's frozen
encoder vector), and `action_chunk` learned action-query tokens, with learned
positional embeddings. A pre-norm transformer encoder attends over all of them (the
observations are all in the past, so nothing leaks from the future); the query tokens'
outputs feed the per-step GMM head, giving a distribution over a_{t..t+h-1}.
"""

from __future__ import annotations

import torch
from torch import nn

from collage.policy.config import ModelConfig
from collage.policy.encoders import ImageEncoder, LowDimEncoder
from collage.policy.gmm import GMMHead, GMMParams, gmm_log_prob


class TransformerGMMPolicy(nn.Module):
    """Maps (low_dim [B, h, D], images {cam: [B, h, H, W, 3] uint8}, text [B, E],
    features [B, h, F] normalised frozen vectors) → GMM."""

    def __init__(
        self, cfg: ModelConfig, lowdim_dim: int, action_dim: int, feature_dim: int = 0
    ) -> None:
        super().__init__()
        if bool(cfg.visual_features) != (feature_dim > 0):
            raise ValueError("feature_dim must be positive exactly when visual_features is set")
        self.cfg = cfg
        self.lowdim_dim = lowdim_dim
        self.action_dim = action_dim
        d = cfg.embed_dim
        fused = 0
        self.lowdim = None
        if cfg.obs_keys:
            self.lowdim = LowDimEncoder(lowdim_dim, cfg.lowdim_hidden, d)
            fused += d
        self.images = nn.ModuleDict(
            {
                cam: ImageEncoder(cfg.resnet_width, cfg.spatial_keypoints, cfg.image_feature_dim)
                for cam in cfg.cameras
            }
        )
        fused += cfg.image_feature_dim * len(cfg.cameras)
        self.visual = None
        if feature_dim:
            # The frozen vector's projection: as wide as one camera's ResNet features.
            self.visual = LowDimEncoder(feature_dim, cfg.lowdim_hidden, cfg.image_feature_dim)
            fused += cfg.image_feature_dim
        self.obs_proj = nn.Linear(fused, d)
        self.text_proj = nn.Linear(cfg.text_dim, d)
        n_tokens = 1 + cfg.frame_stack + cfg.action_chunk
        self.pos = nn.Parameter(torch.zeros(1, n_tokens, d))
        self.queries = nn.Parameter(torch.zeros(1, cfg.action_chunk, d))
        nn.init.normal_(self.pos, std=0.02)
        nn.init.normal_(self.queries, std=0.02)
        self.drop = nn.Dropout(cfg.dropout)
        layer = nn.TransformerEncoderLayer(
            d,
            cfg.num_heads,
            dim_feedforward=4 * d,
            dropout=cfg.dropout,
            activation="gelu",
            batch_first=True,
            norm_first=True,
        )
        self.transformer = nn.TransformerEncoder(layer, cfg.num_layers, enable_nested_tensor=False)
        self.out_norm = nn.LayerNorm(d)
        self.head = GMMHead(d, action_dim, cfg.gmm_modes, cfg.min_std)

    def forward(
        self,
        low_dim: torch.Tensor,
        images: dict[str, torch.Tensor],
        text: torch.Tensor,
        features: torch.Tensor | None = None,
    ) -> GMMParams:
        b, h = low_dim.shape[:2]
        parts: list[torch.Tensor] = []
        if self.lowdim is not None:
            parts.append(self.lowdim(low_dim))
        for cam, enc in self.images.items():
            frames = images[cam]
            feats = enc(frames.reshape(b * h, *frames.shape[2:]))
            parts.append(feats.reshape(b, h, -1))
        if self.visual is not None:
            if features is None:
                raise ValueError("this policy reads frozen visual features; none were given")
            parts.append(self.visual(features))
        obs = self.obs_proj(torch.cat(parts, dim=-1))
        tokens = torch.cat(
            [
                self.text_proj(text).unsqueeze(1),
                obs,
                self.queries.expand(b, -1, -1),
            ],
            dim=1,
        )
        x = self.transformer(self.drop(tokens + self.pos))
        return self.head(self.out_norm(x[:, -self.cfg.action_chunk :]))

    def log_prob(
        self,
        low_dim: torch.Tensor,
        images: dict[str, torch.Tensor],
        text: torch.Tensor,
        actions: torch.Tensor,
        features: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Per-step log-likelihood of normalised actions [B, h, A] → [B, h]."""
        return gmm_log_prob(self(low_dim, images, text, features), actions)


def l2_penalty(model: nn.Module) -> torch.Tensor:
    """||θ||² over weight matrices and kernels (biases, norms and embeddings excluded)."""
    total = torch.zeros((), device=next(model.parameters()).device)
    for name, p in model.named_parameters():
        if p.ndim >= 2 and name not in ("pos", "queries"):
            total = total + p.pow(2).sum()
    return total
