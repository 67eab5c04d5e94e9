"""Motion: the paper's optical-flow autoencoder, trained on the prior's flow.

Architecture (paper, appendix "FLOW"): convolutions reduce a `[2, S, S]` flow field to
one `token_dim` token, a transformer encoder maps it to a `latent_dim` latent (the
embedding); a transformer decoder and transposed convolutions reconstruct the flow;
mean-squared reconstruction loss. With a single token, self-attention reduces to a
learned projection; we keep the paper's shape rather than invent a different one.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from collage.data.episode import Episode
from collage.features.flow import FlowOptions, flow_inputs
from collage.features.trainable import TrainableEncoder
from collage.settings import LearningRate, Positive, Seed, settings


@settings
@dataclass(frozen=True)
class FlowAEConfig(FlowOptions):
    """Flow options plus the autoencoder's shape and training (seed, epochs, lr, frames)."""

    width: Positive = 32
    token_dim: Positive = 512
    latent_dim: Positive = 256
    layers: Positive = 2
    heads: Positive = 8
    seed: Seed = 0
    epochs: Positive = 10
    lr: LearningRate = 1e-3
    max_train_frames: Positive = 4096

    def __post_init__(self) -> None:
        self.check()
        if self.token_dim % self.heads:
            raise ValueError("token_dim must be divisible by heads")
        if min(self.width, self.latent_dim, self.layers, self.max_train_frames) < 1:
            raise ValueError("width, latent_dim, layers and max_train_frames must be >= 1")


def conv_down(size: int, width: int, out_ch: int, in_ch: int = 2) -> tuple[Any, int]:
    """Stride-2 convolutions from `[in_ch, size, size]` to `[ch, 4, 4]`; returns (stack, ch)."""
    from torch import nn

    layers: list[nn.Module] = []
    ch_in, ch = in_ch, width
    for _ in range(int(math.log2(size)) - 2):
        layers += [nn.Conv2d(ch_in, ch, 3, stride=2, padding=1), nn.GELU()]
        ch_in, ch = ch, min(ch * 2, out_ch)
    return nn.Sequential(*layers), ch_in


def conv_up(size: int, ch: int, width: int, out_ch: int = 2) -> Any:
    """Transposed convolutions from `[ch, 4, 4]` back to `[out_ch, size, size]`."""
    from torch import nn

    n = int(math.log2(size)) - 2
    chans = [min(width * 2**k, ch) for k in range(n)][::-1]  # mirror of conv_down
    layers: list[nn.Module] = []
    c_in = ch
    for k in range(n):
        c_out = chans[k + 1] if k + 1 < n else width
        layers += [nn.ConvTranspose2d(c_in, c_out, 4, stride=2, padding=1), nn.GELU()]
        c_in = c_out
    layers.append(nn.Conv2d(c_in, out_ch, 3, padding=1))
    return nn.Sequential(*layers)


def _transformer(d: int, heads: int, layers: int) -> Any:
    from torch import nn

    layer = nn.TransformerEncoderLayer(
        d, heads, dim_feedforward=2 * d, dropout=0.0, batch_first=True, norm_first=True
    )
    return nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)


def build_flow_autoencoder(cfg: FlowAEConfig) -> Any:
    import torch
    from torch import nn

    class FlowAutoencoder(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.down, ch = conv_down(cfg.size, cfg.width, cfg.token_dim)
            self.to_token = nn.Conv2d(ch, cfg.token_dim, 4)  # [ch, 4, 4] → one token
            self.encoder = _transformer(cfg.token_dim, cfg.heads, cfg.layers)
            self.to_latent = nn.Linear(cfg.token_dim, cfg.latent_dim)
            self.from_latent = nn.Linear(cfg.latent_dim, cfg.token_dim)
            self.decoder = _transformer(cfg.token_dim, cfg.heads, cfg.layers)
            self.from_token = nn.ConvTranspose2d(cfg.token_dim, ch, 4)
            self.up = conv_up(cfg.size, ch, cfg.width)

        def encode(self, x: torch.Tensor) -> torch.Tensor:
            token = self.to_token(self.down(x)).flatten(1).unsqueeze(1)
            return self.to_latent(self.encoder(token)[:, 0])

        def decode(self, z: torch.Tensor) -> torch.Tensor:
            token = self.decoder(self.from_latent(z).unsqueeze(1))[:, 0]
            return self.up(self.from_token(token[:, :, None, None]))

    return FlowAutoencoder()


class FlowAEEncoder(TrainableEncoder):
    """Flow (OpenCV DIS by default) → the paper's flow autoencoder latent (256-d)."""

    name: ClassVar[str] = "flow-ae"
    family: ClassVar[str] = "motion"
    Config: ClassVar[type] = FlowAEConfig
    revision: ClassVar[int] = 1  # 1: the last frame repeats the flow before it (was 0)

    @property
    def dim(self) -> int:
        return int(self.config.latent_dim)

    def build_module(self) -> Any:
        return build_flow_autoencoder(self.config)

    def prepare(
        self, episode: Episode, cameras: Sequence[str] | None, start: int, stop: int
    ) -> np.ndarray:
        return flow_inputs(episode, cameras, start, stop, self.config)

    def embed(self, x: Any) -> Any:
        return self.module.encode(x)

    def loss(self, x: Any) -> Any:
        return (self.module.decode(self.module.encode(x)) - x).pow(2).mean()
