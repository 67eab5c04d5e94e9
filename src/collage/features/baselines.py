"""Per-state baseline embeddings trained on the prior: BR and FR VAEs.

- Behavior Retrieval (Du et al., 2023): a VAE over state-action pairs; states are
  retrieved by cosine similarity of the posterior means. Here the input is the
  low-dimensional state (end-effector position and the episode's low-dim observations)
  concatenated with the action, standardised with the prior's statistics; MLP encoder
  and decoder.
- FlowRetrieval (Lin et al., 2024): the same recipe on optical flow, with a
  convolutional VAE over the flow field (frame i to i + j).

The embedding is the posterior mean; the loss is reconstruction MSE plus `beta` × KL
(1e-4 and log-std clamped to ±6, as FlowRetrieval's released code; it uses a ResNet-18
flow encoder where ours is a small convolutional one).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Annotated, Any, ClassVar

import numpy as np
from pydantic import Field

from collage.data.episode import Episode
from collage.errors import UserError
from collage.features.flow import FlowOptions, flow_inputs
from collage.features.motion import conv_down, conv_up
from collage.features.trainable import TrainableEncoder
from collage.settings import IMAGE_SIZE_MAX, LearningRate, NonNegative, Positive, Seed, settings


def _kl(mu: Any, logvar: Any) -> Any:
    return -0.5 * (1 + logvar - mu.pow(2) - logvar.exp()).sum(dim=1).mean()


# the VAE's KL weight (0: a plain autoencoder)
KLWeight = Annotated[float, Field(ge=0.0, le=1e3)]


@settings
@dataclass(frozen=True)
class BRConfig:
    """state_keys: low-dim observation names (None: all, sorted); ee_pos is always in.
    hidden/latent_dim: MLP width and embedding size. beta: KL weight."""

    state_keys: tuple[str, ...] | None = None
    hidden: Positive = 256
    latent_dim: Positive = 128
    beta: KLWeight = 1e-4
    input_dim: NonNegative = 0  # 0: inferred from the data at fit time
    seed: Seed = 0
    epochs: Positive = 20
    lr: LearningRate = 1e-3
    max_train_frames: Positive = 100_000

    def __post_init__(self) -> None:
        if self.state_keys is not None:
            object.__setattr__(self, "state_keys", tuple(self.state_keys))
        if min(self.hidden, self.latent_dim, self.max_train_frames) < 1 or self.beta < 0:
            raise ValueError("hidden, latent_dim, max_train_frames must be >= 1, beta >= 0")


class BehaviorRetrievalVAE(TrainableEncoder):
    """BR's state-action VAE; one vector per frame (posterior mean)."""

    name: ClassVar[str] = "br-vae"
    family: ClassVar[str] = "state"
    Config: ClassVar[type] = BRConfig

    def __init__(self, config: BRConfig) -> None:
        self._input_dim = config.input_dim
        super().__init__(config)

    @property
    def dim(self) -> int:
        return int(self.config.latent_dim)

    def build_module(self) -> Any:
        import torch
        from torch import nn

        cfg, d = self.config, max(1, self._input_dim)

        class StateActionVAE(nn.Module):
            def __init__(self) -> None:
                super().__init__()
                self.register_buffer("mean", torch.zeros(d))
                self.register_buffer("std", torch.ones(d))
                self.enc = nn.Sequential(
                    nn.Linear(d, cfg.hidden),
                    nn.ReLU(),
                    nn.Linear(cfg.hidden, cfg.hidden),
                    nn.ReLU(),
                    nn.Linear(cfg.hidden, 2 * cfg.latent_dim),
                )
                self.dec = nn.Sequential(
                    nn.Linear(cfg.latent_dim, cfg.hidden),
                    nn.ReLU(),
                    nn.Linear(cfg.hidden, cfg.hidden),
                    nn.ReLU(),
                    nn.Linear(cfg.hidden, d),
                )

            def posterior(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
                mu, logvar = self.enc((x - self.mean) / self.std).chunk(2, dim=1)
                return mu, logvar.clamp(-12, 12)

        return StateActionVAE()

    def reads(self) -> tuple[str, ...]:
        keys = self.config.state_keys
        low_dim = ("low_dim",) if keys is None else tuple(f"low_dim/{k}" for k in keys)
        return ("ee_pos", *low_dim, "actions")

    def features(self, episode: Episode, start: int, stop: int) -> np.ndarray:
        keys = self.config.state_keys
        names = sorted(episode.low_dim) if keys is None else list(keys)
        missing = [k for k in names if k not in episode.low_dim]
        if missing:
            raise UserError(
                f"encoder br-vae: episode {episode.key} has no low-dim {', '.join(missing)} "
                f"(has: {', '.join(sorted(episode.low_dim)) or 'none'})"
            )
        parts = [np.asarray(episode.ee_pos[start:stop], dtype=np.float32)]
        parts += [
            np.asarray(episode.low_dim[k][start:stop], dtype=np.float32).reshape(stop - start, -1)
            for k in names
        ]
        parts.append(np.asarray(episode.actions[start:stop], dtype=np.float32))
        return np.concatenate(parts, axis=1)

    def prepare(
        self, episode: Episode, cameras: Sequence[str] | None, start: int, stop: int
    ) -> np.ndarray:
        x = self.features(episode, start, stop)
        if self._input_dim and x.shape[1] != self._input_dim:
            raise UserError(
                f"encoder br-vae: episode {episode.key} has {x.shape[1]} state-action values, "
                f"the model was built for {self._input_dim}"
            )
        return x[:, None]

    def training_inputs(
        self,
        dataset: Any,
        cameras: Sequence[str] | None,
        max_frames: int,
        progress: bool = False,
    ) -> np.ndarray:
        if len(dataset) and not self._input_dim:
            # The input width is only known from the data: rebuild, seeded, at that width.
            import dataclasses

            import torch

            self._input_dim = int(self.features(dataset[0], 0, 1).shape[1])
            self.config = dataclasses.replace(self.config, input_dim=self._input_dim)
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(int(self.config.seed))
                self.module = self.build_module()
        return super().training_inputs(dataset, cameras, max_frames, progress)

    def prepare_training(self, data: Any) -> None:
        self.module.mean.copy_(data.mean(dim=0))
        self.module.std.copy_(data.std(dim=0).clamp_min(1e-6))

    def embed(self, x: Any) -> Any:
        return self.module.posterior(x)[0]

    def loss(self, x: Any) -> Any:
        import torch

        mu, logvar = self.module.posterior(x)
        z = mu + torch.randn_like(mu) * (0.5 * logvar).exp()
        target = (x - self.module.mean) / self.module.std
        return (self.module.dec(z) - target).pow(2).mean() + self.config.beta * _kl(mu, logvar)


@settings
@dataclass(frozen=True)
class FRConfig(FlowOptions):
    """Flow options plus the VAE's shape (width, latent_dim, beta) and training."""

    size: Annotated[int, Field(ge=16, le=IMAGE_SIZE_MAX)] = 64
    width: Positive = 32
    latent_dim: Positive = 128
    beta: KLWeight = 1e-4
    seed: Seed = 0
    epochs: Positive = 10
    lr: LearningRate = 1e-3
    max_train_frames: Positive = 4096

    def __post_init__(self) -> None:
        self.check()
        if min(self.width, self.latent_dim, self.max_train_frames) < 1 or self.beta < 0:
            raise ValueError("width, latent_dim, max_train_frames must be >= 1, beta >= 0")


class FlowRetrievalVAE(TrainableEncoder):
    """FR's optical-flow VAE (convolutional); one vector per frame (posterior mean)."""

    name: ClassVar[str] = "fr-vae"
    family: ClassVar[str] = "motion"
    Config: ClassVar[type] = FRConfig
    revision: ClassVar[int] = 1  # 1: the last frame repeats the flow before it (was 0)

    @property
    def dim(self) -> int:
        return int(self.config.latent_dim)

    def build_module(self) -> Any:
        import torch
        from torch import nn

        cfg = self.config

        class FlowVAE(nn.Module):
            def __init__(self) -> None:
                super().__init__()
                self.down, ch = conv_down(cfg.size, cfg.width, 8 * cfg.width)
                self.head = nn.Linear(ch * 16, 2 * cfg.latent_dim)
                self.unhead = nn.Linear(cfg.latent_dim, ch * 16)
                self.up = conv_up(cfg.size, ch, cfg.width)
                self.ch = ch

            def posterior(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
                mu, logvar = self.head(self.down(x).flatten(1)).chunk(2, dim=1)
                return mu, logvar.clamp(-12, 12)

            def decode(self, z: torch.Tensor) -> torch.Tensor:
                return self.up(self.unhead(z).view(-1, self.ch, 4, 4))

        return FlowVAE()

    def prepare(
        self, episode: Episode, cameras: Sequence[str] | None, start: int, stop: int
    ) -> np.ndarray:
        return flow_inputs(episode, cameras, start, stop, self.config)

    def embed(self, x: Any) -> Any:
        return self.module.posterior(x)[0]

    def loss(self, x: Any) -> Any:
        import torch

        mu, logvar = self.module.posterior(x)
        z = mu + torch.randn_like(mu) * (0.5 * logvar).exp()
        return (self.module.decode(z) - x).pow(2).mean() + self.config.beta * _kl(mu, logvar)
