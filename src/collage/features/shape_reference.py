"""PointNet++ as `shape.py` ran it at encoder revision 0: the reference the fast path is
tested and benchmarked against (tests/test_shape_fast.py, benchmarks/bench_shape.py).

Same weights (a module from `shape.build_pointnet2`), the straightforward evaluation:
farthest point sampling as a torch loop over centroids, ball query by a full sort,
grouped coordinates and features concatenated and run through Conv2d + BatchNorm2d +
ReLU on `[B, C, k, S]`. Not used by the encoder itself.
"""

from __future__ import annotations

from typing import Any

# The per-frame back-projection is unchanged since revision 0: the reference uses the
# encoder's own (tests compare `prepare`'s assembled clouds against it frame by frame).
from collage.features.shape import point_cloud  # noqa: F401  (part of this module's API)


def farthest_points(xyz: Any, n: int) -> Any:
    """Indices `[B, n]` of farthest point sampling, starting from point 0 (deterministic)."""
    import torch

    b, m, _ = xyz.shape
    idx = torch.zeros(b, n, dtype=torch.long)
    dist = torch.full((b, m), float("inf"))
    cur = torch.zeros(b, dtype=torch.long)
    rows = torch.arange(b)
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

    m = xyz.shape[1]
    d = torch.cdist(centres, xyz).pow(2)
    idx = torch.arange(m).expand_as(d).clone()
    idx[d > radius**2] = m
    idx = idx.sort(dim=-1).values[..., :k]
    first = idx[..., :1].expand_as(idx)
    return torch.where(idx == m, first, idx)


def _gather(x: Any, idx: Any) -> Any:
    b = x.shape[0]
    flat = idx.reshape(b, -1)
    out = x.gather(1, flat[..., None].expand(-1, -1, x.shape[-1]))
    return out.reshape(*idx.shape, x.shape[-1])


def _set_abstraction(sa: Any, xyz: Any, feats: Any) -> tuple[Any, Any]:
    import torch

    if sa.spec is None:
        new_xyz = xyz.new_zeros(xyz.shape[0], 1, 3)
        grouped = xyz[:, None]
        g_feats = None if feats is None else feats[:, None]
    else:
        n, radius, k = sa.spec
        new_xyz = _gather(xyz, farthest_points(xyz, int(n)))
        idx = ball_query(xyz, new_xyz, float(radius), int(k))
        grouped = _gather(xyz, idx) - new_xyz[:, :, None]
        g_feats = None if feats is None else _gather(feats, idx)
    x = grouped if g_feats is None else torch.cat([grouped, g_feats], dim=-1)
    x = x.permute(0, 3, 2, 1)  # [B, C, k, S]
    for conv, bn in zip(sa.mlp_convs, sa.mlp_bns, strict=True):
        x = torch.relu(bn(conv(x)))
    return new_xyz, x.max(dim=2).values.transpose(1, 2)


def reference_encode(module: Any, xyz: Any) -> Any:
    """The 256-d (embed_dim) output of `module` on clouds `[B, N, 3]`, the old way."""
    import torch

    l1_xyz, l1 = _set_abstraction(module.sa1, xyz, None)
    l2_xyz, l2 = _set_abstraction(module.sa2, l1_xyz, l1)
    _, l3 = _set_abstraction(module.sa3, l2_xyz, l2)
    x = torch.relu(module.bn1(module.fc1(l3[:, 0])))
    return torch.relu(module.bn2(module.fc2(x)))
