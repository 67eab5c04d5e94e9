"""Shape: depth + foreground mask + intrinsics → point cloud → PointNet++ (256-d).

The point cloud is the back-projected foreground (mask > 0, finite positive depth) in
the camera frame, `num_points` points picked at evenly spaced positions of the
raster-ordered foreground pixels (deterministic, spatially stratified), then centred
(and, with `normalize`, scaled into the unit sphere as ModelNet40 models expect).

The encoder is PointNet++'s single-scale-grouping classifier up to its 256-d layer:
three set-abstraction levels (farthest point sampling from index 0, ball query, shared
MLPs, max pool) and two fully connected layers. Module names follow the widely used
PyTorch port (`sa1.mlp_convs.0`, ..., `fc1`, `bn1`, `fc2`, `bn2`), so its
ModelNet40 `model_state_dict` can be given as `checkpoint` (its `fc3` is ignored).
Without one, the encoder is trained as a point-cloud autoencoder (Chamfer loss) on the
prior. The embedding's metadata (`weights_source`) says which.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, ClassVar

import numpy as np
from pydantic import Field

from collage.data.episode import Camera, Episode
from collage.errors import UserError
from collage.features.base import hash_file, select_cameras
from collage.features.trainable import TrainableEncoder
from collage.settings import LearningRate, Positive, Seed, settings


def point_cloud(
    depth: np.ndarray,
    mask: np.ndarray,
    intrinsics: np.ndarray,
    num_points: int,
    *,
    normalize: bool = False,
) -> np.ndarray:
    """`[num_points, 3]` float32 centred foreground points of one depth frame (zeros if none)."""
    fg = (np.asarray(mask) > 0) & np.isfinite(depth) & (depth > 0)
    v, u = np.nonzero(fg)
    if not len(v):
        return np.zeros((num_points, 3), dtype=np.float32)
    pick = np.linspace(0, len(v) - 1, num_points).round().astype(np.int64)
    v, u = v[pick], u[pick]
    z = depth[v, u].astype(np.float64)
    k = np.asarray(intrinsics, dtype=np.float64)
    x = (u - k[0, 2]) * z / k[0, 0]
    y = (v - k[1, 2]) * z / k[1, 1]
    pts = np.stack([x, y, z], axis=1)
    pts -= pts.mean(axis=0)
    if normalize:
        pts /= max(float(np.linalg.norm(pts, axis=1).max()), 1e-9)
    return pts.astype(np.float32)


def camera_clouds(
    cam: Camera, name: str, start: int, stop: int, num_points: int, normalize: bool
) -> np.ndarray:
    if cam.depth is None or cam.intrinsics is None:
        raise UserError(f"camera {name}: shape needs depth and intrinsics")
    depth = np.asarray(cam.depth[start:stop], dtype=np.float32)
    if cam.segmentation is not None:
        mask = np.asarray(cam.segmentation[start:stop])
    else:
        mask = np.ones(depth.shape, dtype=np.uint8)  # no mask: every valid depth pixel
    return np.stack(
        [
            point_cloud(depth[i], mask[i], cam.intrinsics, num_points, normalize=normalize)
            for i in range(len(depth))
        ]
    )


# a ball query's radius, in the cloud's units (metres, or 1 when normalized)
Radius = Annotated[float, Field(gt=0.0, le=1e3)]


@settings
@dataclass(frozen=True)
class PointNetConfig:
    """num_points: points per cloud. checkpoint: PointNet++ (SSG classifier) state dict.
    sa1/sa2: (centroids, radius, neighbours) of the first two set-abstraction levels.
    width: channel multiplier (1.0 is the published network; needed for checkpoints).
    require_mask: refuse cameras without segmentation instead of using all depth."""

    num_points: Positive = 1024
    normalize: bool = False
    checkpoint: str | None = None
    sa1: tuple[Positive, Radius, Positive] = (512, 0.2, 32)
    sa2: tuple[Positive, Radius, Positive] = (128, 0.4, 64)
    width: Annotated[float, Field(gt=0.0, le=64.0)] = 1.0
    embed_dim: Positive = 256
    decoder_points: Positive = 512
    require_mask: bool = True
    seed: Seed = 0
    epochs: Positive = 10
    lr: LearningRate = 1e-3
    max_train_frames: Positive = 4096

    def __post_init__(self) -> None:
        object.__setattr__(self, "sa1", tuple(self.sa1))
        object.__setattr__(self, "sa2", tuple(self.sa2))
        if self.num_points < 8 or not 0 < self.sa2[0] <= self.sa1[0] <= self.num_points:
            raise ValueError("need num_points >= sa1 centroids >= sa2 centroids > 0")
        if self.checkpoint is not None and not Path(self.checkpoint).is_file():
            raise ValueError(f"checkpoint {self.checkpoint}: no such file")


def farthest_points(xyz: Any, n: int) -> Any:
    """Indices `[B, n]` of farthest point sampling, starting from point 0 (deterministic).

    On the CPU a numba kernel (the whole loop over centroids compiled, parallel over
    clouds); elsewhere a torch loop. Both give revision 0's indices exactly."""
    import torch

    if xyz.device.type != "cpu" or xyz.dtype != torch.float32:
        return farthest_points_torch(xyz, n)
    from collage.features import point_kernels

    pts = np.ascontiguousarray(xyz.detach().numpy())
    return torch.from_numpy(point_kernels.farthest_points(pts, int(n)))


def farthest_points_torch(xyz: Any, n: int) -> Any:
    """`farthest_points` as torch operations, on xyz's device."""
    import torch

    b, m, _ = xyz.shape
    dev = xyz.device
    idx = torch.zeros(b, n, dtype=torch.long, device=dev)
    dist = torch.full((b, m), float("inf"), device=dev, dtype=xyz.dtype)
    cur = torch.zeros(b, dtype=torch.long, device=dev)
    rows = torch.arange(b, device=dev)
    for i in range(n):
        idx[:, i] = cur
        d = (xyz - xyz[rows, cur][:, None]).pow(2).sum(-1)
        dist = torch.minimum(dist, d)
        cur = dist.argmax(dim=1)
    return idx


def ball_query(xyz: Any, centres: Any, radius: float, k: int) -> Any:
    """Indices `[B, S, k]` of the first k points within `radius` of each centre (padded
    with the first one; the centre itself always qualifies)."""
    import torch

    far = torch.cdist(centres, xyz).pow(2) > radius**2  # revision 0's distances, exactly
    if far.device.type != "cpu":
        return first_in_ball_torch(far, k)
    from collage.features import point_kernels

    b, s, m = far.shape
    flat = point_kernels.first_in_ball(far.reshape(b * s, m).numpy(), int(k))
    return torch.from_numpy(flat).reshape(b, s, int(k))


def first_in_ball_torch(far: Any, k: int) -> Any:
    """The first k indices where `far` [..., M] is False, padded with the first one."""
    import torch

    m = far.shape[-1]
    idx = torch.arange(m, device=far.device).expand_as(far).masked_fill(far, m)
    idx = idx.topk(k, dim=-1, largest=False, sorted=True).values
    first = idx[..., :1].expand_as(idx)
    return torch.where(idx == m, first, idx)


def _gather(x: Any, idx: Any) -> Any:
    """x `[B, N, C]`, idx `[B, ...]` → `[B, ..., C]` (whole rows: index_select, which
    copies rows, where gather with an expanded index goes element by element)."""
    import torch

    b, n, c = x.shape
    base = torch.arange(b, device=idx.device).mul_(n).reshape(b, *[1] * (idx.dim() - 1))
    rows = (idx + base).reshape(-1)
    return x.reshape(b * n, c).index_select(0, rows).reshape(*idx.shape, c)


def _layer(conv: Any, bn: Any) -> tuple[Any, Any]:
    """A 1x1 conv's weight `[C_out, C_in]` and bias, with an eval-mode BatchNorm folded in."""
    import torch

    w, b = conv.weight[:, :, 0, 0], conv.bias
    if bn.training:
        return w, b
    scale = bn.weight * torch.rsqrt(bn.running_var + bn.eps)
    return w * scale[:, None], (b - bn.running_mean) * scale + bn.bias


def _norm_relu(h: Any, bn: Any) -> Any:
    """ReLU after the BatchNorm, which only a training-mode forward applies here (eval
    mode folds it into the layer, `_layer`)."""
    import torch

    if bn.training:
        # As [1, C, rows, 1]: torch's channels-last statistics ([rows, C, 1, 1]) lose
        # digits to cancellation (1e-4 relative on a narrow channel); this layout does not.
        c = h.shape[-1]
        flat = h.reshape(-1, c).T.reshape(1, c, -1, 1).contiguous()
        h = bn(flat).reshape(c, -1).T.reshape(h.shape)
    return torch.relu(h) if torch.is_grad_enabled() else h.relu_()


GROUP_ROWS = 16384  # grouped points per slice of the eval MLP (cache-sized activations;
# fewer slices mean fewer thread barriers, which cost most on a loaded machine)


def _grouped_mlp_max(per_point: Any, per_centre: Any, idx: Any, layers: list[Any]) -> Any:
    """Inference: relu(per_point[idx] - per_centre), the remaining (folded) layers, max
    over each group; `[B, S, C]`. Slices of about GROUP_ROWS grouped points go through
    every layer at once, so no full-size activation is ever written to memory."""
    import torch

    b, n, c = per_point.shape
    s, k = idx.shape[1:]
    flat_p = per_point.reshape(b * n, c)
    flat_q = per_centre.reshape(b * s, c)
    base = torch.arange(b, device=idx.device).mul_(n)[:, None, None]
    flat_idx = (idx + base).reshape(b * s, k)
    out = per_point.new_empty(b * s, layers[-1][0].shape[0] if layers else c)
    step = max(1, GROUP_ROWS // k)
    for lo in range(0, b * s, step):
        hi = min(lo + step, b * s)
        x = flat_p.index_select(0, flat_idx[lo:hi].reshape(-1)).view(hi - lo, k, c)
        x = x.sub_(flat_q[lo:hi, None]).relu_().view(-1, c)
        for w, bias in layers:
            x = torch.mm(x, w.T).add_(bias).relu_()
        out[lo:hi] = x.view(hi - lo, k, -1).amax(dim=1)
    return out.view(b, s, -1)


def _split_inference(fn: Any, xyz: Any) -> Any:
    """fn over xyz's clouds, the batch split across torch's intra-op threads, each part
    on one thread: the network is many small operations, and on a busy machine every
    parallel region's barrier waits for a descheduled thread (2 threads ran 3x slower
    than 1). Each cloud's vector does not depend on the split (BatchNorm is folded)."""
    import torch

    threads = torch.get_num_threads()
    if threads <= 1 or xyz.shape[0] < 2 or xyz.device.type != "cpu":
        return fn(xyz)
    from concurrent.futures import ThreadPoolExecutor

    parts = xyz.tensor_split(min(threads, xyz.shape[0]))
    torch.set_num_threads(1)
    try:
        with ThreadPoolExecutor(len(parts)) as pool:
            outs = list(pool.map(lambda part: _inference_call(fn, part), parts))
    finally:
        torch.set_num_threads(threads)
    return torch.cat(outs)


def _inference_call(fn: Any, part: Any) -> Any:
    import torch

    with torch.inference_mode():  # grad mode is per thread
        return fn(part)


def build_pointnet2(cfg: PointNetConfig) -> Any:
    import torch
    from torch import nn

    def w(c: int) -> int:
        return max(4, round(c * cfg.width))

    class SetAbstraction(nn.Module):
        def __init__(self, spec: tuple[int, float, int] | None, in_ch: int, mlp: list[int]):
            super().__init__()
            self.spec = spec
            self.mlp_convs = nn.ModuleList()
            self.mlp_bns = nn.ModuleList()
            for c in mlp:
                self.mlp_convs.append(nn.Conv2d(in_ch, c, 1))
                self.mlp_bns.append(nn.BatchNorm2d(c))
                in_ch = c

        def forward(self, xyz: torch.Tensor, feats: torch.Tensor | None) -> Any:
            # The first layer is linear in (point - centre, features): evaluate it once
            # per point and once per centre, not once per grouped point (k times).
            layers = [_layer(c, bn) for c, bn in zip(self.mlp_convs, self.mlp_bns, strict=True)]
            w, bias = layers[0]
            per_point = xyz @ w[:, :3].T
            if feats is not None:
                per_point = per_point + feats @ w[:, 3:].T
            if self.spec is None:  # group all points around the origin
                new_xyz = xyz.new_zeros(xyz.shape[0], 1, 3)
                idx = torch.arange(xyz.shape[1], device=xyz.device).expand(xyz.shape[0], 1, -1)
            else:
                n, radius, k = self.spec
                new_xyz = _gather(xyz, farthest_points(xyz, int(n)))
                idx = ball_query(xyz, new_xyz, float(radius), int(k))
            per_centre = new_xyz @ w[:, :3].T - bias
            if not (self.training or torch.is_grad_enabled()):
                return new_xyz, _grouped_mlp_max(per_point, per_centre, idx, layers[1:])
            h = _gather(per_point, idx) - per_centre[:, :, None]
            h = _norm_relu(h, self.mlp_bns[0])  # [B, S, k, C], channels last
            for (w, bias), bn in zip(layers[1:], self.mlp_bns[1:], strict=True):
                h = _norm_relu(nn.functional.linear(h, w, bias), bn)
            return new_xyz, h.amax(dim=2)  # [B, S, C]

    class PointNet2(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.sa1 = SetAbstraction(cfg.sa1, 3, [w(64), w(64), w(128)])
            self.sa2 = SetAbstraction(cfg.sa2, w(128) + 3, [w(128), w(128), w(256)])
            self.sa3 = SetAbstraction(None, w(256) + 3, [w(256), w(512), w(1024)])
            self.fc1 = nn.Linear(w(1024), w(512))
            self.bn1 = nn.BatchNorm1d(w(512))
            self.fc2 = nn.Linear(w(512), cfg.embed_dim)
            self.bn2 = nn.BatchNorm1d(cfg.embed_dim)
            # Point-cloud autoencoder head (unused, and absent, with a checkpoint).
            self.decoder = nn.Sequential(
                nn.Linear(cfg.embed_dim, w(512)),
                nn.ReLU(),
                nn.Linear(w(512), 3 * cfg.decoder_points),
            )

        def encode(self, xyz: torch.Tensor) -> torch.Tensor:
            if not (self.training or torch.is_grad_enabled()):
                return _split_inference(self._encode, xyz)
            return self._encode(xyz)

        def _encode(self, xyz: torch.Tensor) -> torch.Tensor:
            l1_xyz, l1 = self.sa1(xyz, None)
            l2_xyz, l2 = self.sa2(l1_xyz, l1)
            _, l3 = self.sa3(l2_xyz, l2)
            x = torch.relu(self.bn1(self.fc1(l3[:, 0])))
            return torch.relu(self.bn2(self.fc2(x)))

        def decode(self, z: torch.Tensor) -> torch.Tensor:
            return self.decoder(z).view(z.shape[0], -1, 3)

    return PointNet2()


def chamfer(a: Any, b: Any) -> Any:
    """Symmetric Chamfer distance (mean squared nearest-neighbour distance both ways)."""
    import torch

    d = torch.cdist(a, b).pow(2)
    return d.min(dim=2).values.mean() + d.min(dim=1).values.mean()


class PointNet2Encoder(TrainableEncoder):
    """PointNet++ over the foreground point cloud; checkpoint-loaded or AE-trained."""

    name: ClassVar[str] = "pointnet2"
    family: ClassVar[str] = "shape"
    # 1: eval-mode BatchNorm folded into the layers and the first layer evaluated per
    # point: vectors within 1e-5 (relative) of revision 0's (tests/test_shape_fast.py)
    revision: ClassVar[int] = 1
    Config: ClassVar[type] = PointNetConfig

    def __init__(self, config: PointNetConfig) -> None:
        super().__init__(config)
        if config.checkpoint is not None:
            self._load_checkpoint(Path(config.checkpoint))

    @property
    def dim(self) -> int:
        return int(self.config.embed_dim)

    def build_module(self) -> Any:
        return build_pointnet2(self.config)

    def _load_checkpoint(self, path: Path) -> None:
        import torch

        try:
            raw = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as err:  # torch raises many types for a bad file
            raise UserError(
                f"{path}: not a readable PointNet++ checkpoint (torch.load failed with "
                f"{type(err).__name__})"
            ) from err
        state = (
            raw.get("model_state_dict", raw.get("state_dict", raw))
            if isinstance(raw, dict)
            else None
        )
        if not isinstance(state, dict):
            raise UserError(f"{path}: no state dict inside")
        state = {k.removeprefix("module."): v for k, v in state.items()}
        own = self.module.state_dict()
        missing = [k for k in own if not k.startswith("decoder.") and k not in state]
        if missing:
            raise UserError(
                f"{path}: not a PointNet++ SSG classifier state dict for this config "
                f"(missing {', '.join(missing[:3])}...); width must be 1.0, embed_dim 256"
            )
        try:
            self.module.load_state_dict({k: v for k, v in state.items() if k in own}, strict=False)
        except RuntimeError as err:
            raise UserError(f"{path}: shapes do not match PointNet++ SSG ({err})") from err
        self.module.eval()
        self.trained_on = {"checkpoint": path.name, "checkpoint_hash": hash_file(str(path))}
        self._weights_hash = None

    def metadata(self) -> dict[str, Any]:
        source = "checkpoint" if self.config.checkpoint else "autoencoder trained on the prior"
        return {**super().metadata(), "weights_source": source}

    def weights_hash(self) -> str:
        if self._weights_hash is None:
            from collage.features.base import hash_state_dict

            state = self.module.state_dict()
            if self.config.checkpoint:  # the untrained decoder is no part of the embedding
                state = {k: v for k, v in state.items() if not k.startswith("decoder.")}
            self._weights_hash = hash_state_dict(state)
        return self._weights_hash

    def reads(self) -> tuple[str, ...]:
        streams = ("depth", "segmentation") if self.config.require_mask else ("depth",)
        return (*streams, "intrinsics")

    def prepare(
        self, episode: Episode, cameras: Sequence[str] | None, start: int, stop: int
    ) -> np.ndarray:
        streams = ("depth", "segmentation") if self.config.require_mask else ("depth",)
        names = select_cameras(episode, cameras, streams)
        return np.stack(
            [
                camera_clouds(
                    episode.cameras[n],
                    n,
                    start,
                    stop,
                    self.config.num_points,
                    self.config.normalize,
                )
                for n in names
            ],
            axis=1,
        )

    def embed(self, x: Any) -> Any:
        return self.module.encode(x)

    def fit(self, dataset: Any, **kwargs: Any) -> TrainableEncoder:
        if self.config.checkpoint:
            raise UserError("encoder pointnet2: loaded from a checkpoint; it is not trained here")
        return super().fit(dataset, **kwargs)

    def loss(self, x: Any) -> Any:
        return chamfer(self.module.decode(self.module.encode(x)), x)
