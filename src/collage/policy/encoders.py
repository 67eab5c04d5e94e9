"""Observation encoders: an MLP for low-dimensional vectors, ResNet-18 for RGB cameras.

The image encoder follows robomimic's visual core: a ResNet-18 trunk (no pooling or
classifier) with GroupNorm instead of BatchNorm, trained from scratch, then a spatial
softmax that turns each feature map into expected 2-D keypoint coordinates, then a linear
layer. `width` scales every stage's channels (64 is the standard network).
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F


def _norm(channels: int) -> nn.GroupNorm:
    # robomimic replaces BatchNorm with GroupNorm(channels // 16) for small, varied batches.
    return nn.GroupNorm(max(1, channels // 16), channels)


class BasicBlock(nn.Module):
    """Two 3×3 convolutions with a residual connection (ResNet-18/34 block)."""

    def __init__(self, c_in: int, c_out: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False)
        self.norm1 = _norm(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, padding=1, bias=False)
        self.norm2 = _norm(c_out)
        self.shortcut: nn.Module = nn.Identity()
        if stride != 1 or c_in != c_out:
            self.shortcut = nn.Sequential(
                nn.Conv2d(c_in, c_out, 1, stride=stride, bias=False), _norm(c_out)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.norm1(self.conv1(x)))
        y = self.norm2(self.conv2(y))
        return F.relu(y + self.shortcut(x))


class ResNet18GN(nn.Module):
    """ResNet-18 trunk: [N, 3, H, W] → [N, 8·width, H/32, W/32]."""

    def __init__(self, width: int = 64) -> None:
        super().__init__()
        self.stem = nn.Sequential(
            nn.Conv2d(3, width, 7, stride=2, padding=3, bias=False),
            _norm(width),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(3, stride=2, padding=1),
        )
        stages: list[nn.Module] = []
        c_in = width
        for i, mult in enumerate((1, 2, 4, 8)):
            c_out = width * mult
            stride = 1 if i == 0 else 2
            stages += [BasicBlock(c_in, c_out, stride), BasicBlock(c_out, c_out, 1)]
            c_in = c_out
        self.stages = nn.Sequential(*stages)
        self.out_channels = c_in

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.stages(self.stem(x))


class SpatialSoftmax(nn.Module):
    """Feature maps → expected (x, y) of `keypoints` learned attention maps: [N, 2·K]."""

    def __init__(self, channels: int, keypoints: int) -> None:
        super().__init__()
        self.keypoint_conv = nn.Conv2d(channels, keypoints, 1)
        self.log_temperature = nn.Parameter(torch.zeros(()))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.keypoint_conv(x)
        n, k, h, w = x.shape
        ys = torch.linspace(-1.0, 1.0, h, device=x.device, dtype=x.dtype)
        xs = torch.linspace(-1.0, 1.0, w, device=x.device, dtype=x.dtype)
        attn = F.softmax(x.reshape(n, k, h * w) / self.log_temperature.exp(), dim=-1)
        attn = attn.reshape(n, k, h, w)
        ex = (attn.sum(2) * xs).sum(-1)
        ey = (attn.sum(3) * ys).sum(-1)
        return torch.stack([ex, ey], dim=-1).reshape(n, 2 * k)


class ImageEncoder(nn.Module):
    """uint8 frames [N, H, W, 3] → features [N, out_dim]."""

    def __init__(self, width: int, keypoints: int, out_dim: int) -> None:
        super().__init__()
        self.trunk = ResNet18GN(width)
        self.pool = SpatialSoftmax(self.trunk.out_channels, keypoints)
        self.proj = nn.Linear(2 * keypoints, out_dim)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        x = frames.permute(0, 3, 1, 2).float().div_(255.0).sub_(0.5).mul_(2.0)
        return self.proj(self.pool(self.trunk(x)))


class LowDimEncoder(nn.Module):
    """Normalised vectors [N, D] → features [N, out_dim] (two-layer MLP)."""

    def __init__(self, in_dim: int, hidden: int, out_dim: int) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(in_dim, hidden), nn.GELU(), nn.Linear(hidden, out_dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)
