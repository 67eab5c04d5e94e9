"""PointNet++'s fast path against revision 0 (`collage.features.shape_reference`).

Sampling and grouping indices are identical; the vectors agree within TOL relative to
their scale (eval-mode BatchNorm is folded into the layers and the first layer runs per
point, which only reorders float32 rounding); training-mode forwards agree too.
"""

from __future__ import annotations

import importlib.util
import os

import numpy as np
import pytest
import torch

from collage.features import shape_reference as ref
from collage.features.shape import (
    PointNet2Encoder,
    PointNetConfig,
    ball_query,
    build_pointnet2,
    camera_clouds,
    farthest_points,
    farthest_points_torch,
    first_in_ball_torch,
)
from features_helpers import one_torch_thread

TOL = 1e-5  # max |new - reference| / max |reference|
SMALL = PointNetConfig(
    num_points=128, sa1=(32, 0.3, 16), sa2=(8, 0.6, 16), embed_dim=64, decoder_points=32, width=0.5
)

_single_thread = pytest.fixture(autouse=True)(one_torch_thread)


def _clouds(seed: int, b: int, m: int, scale: float = 0.5) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(b, m, 3, generator=g) * scale
    x[:, m // 2 : m // 2 + 4] = x[:, :1]  # duplicate points: ties in sampling and grouping
    return x


def _module(cfg: PointNetConfig, clouds: torch.Tensor) -> torch.nn.Module:
    """Seeded weights with non-trivial BatchNorm statistics (a few train-mode passes)."""
    torch.manual_seed(cfg.seed)
    m = build_pointnet2(cfg).train()
    with torch.no_grad():
        for _ in range(3):
            m.encode(clouds)
    return m.eval()


def _close(new: torch.Tensor, old: torch.Tensor) -> None:
    err = float((new - old).abs().max().detach())
    scale = float(old.abs().max().detach())
    assert scale > 0 and err <= TOL * scale, (err, scale)


@pytest.mark.parametrize("seed", range(4))
def test_sampling_and_grouping_are_revision_0s(seed: int) -> None:
    x = _clouds(seed, 3, 200 + 37 * seed)
    for fps in (farthest_points, farthest_points_torch):
        idx = fps(x, 50)
        assert torch.equal(idx, ref.farthest_points(x, 50))
    centres = ref._gather(x, ref.farthest_points(x, 50))
    for radius, k in ((0.2, 8), (0.5, 32), (3.0, 64)):
        want = ref.ball_query(x, centres, radius, k)
        assert torch.equal(ball_query(x, centres, radius, k), want)
        far = torch.cdist(centres, x).pow(2) > radius**2
        assert torch.equal(first_in_ball_torch(far, k), want)


@pytest.mark.parametrize(
    "cfg",
    [SMALL, PointNetConfig(num_points=256, sa1=(64, 0.2, 16), sa2=(16, 0.4, 16), embed_dim=128)],
)
def test_vectors_match_revision_0_on_random_clouds(cfg: PointNetConfig) -> None:
    x = _clouds(7, 6, cfg.num_points)
    m = _module(cfg, x)
    with torch.inference_mode():
        _close(m.encode(x), ref.reference_encode(m, x))
        _close(m.encode(x[:1]), ref.reference_encode(m, x[:1]))  # a batch of one


def test_inference_split_over_threads() -> None:
    # with 2 intra-op threads the batch is split, each part on one thread: the same
    # vectors, bit for bit, as the parts run one after another
    x = _clouds(5, 5, SMALL.num_points)
    m = _module(SMALL, x)
    with torch.inference_mode():
        one = torch.cat([m.encode(p) for p in x.tensor_split(2)])
        torch.set_num_threads(2)
        try:
            two = m.encode(x)
            assert torch.get_num_threads() == 2  # restored
        finally:
            torch.set_num_threads(1)
        assert torch.equal(one, two)
        _close(two, ref.reference_encode(m, x))


def test_training_forward_matches_revision_0() -> None:
    x = _clouds(3, 5, SMALL.num_points)
    a = _module(SMALL, x).train()
    b = _module(SMALL, x).train()
    out_a = a.encode(x)
    out_b = ref.reference_encode(b, x)
    _close(out_a, out_b)
    out_a.sum().backward()
    out_b.sum().backward()
    ga, gb = a.sa2.mlp_convs[0].weight.grad, b.sa2.mlp_convs[0].weight.grad
    assert float((ga - gb).abs().max()) <= 1e-4 * float(gb.abs().max())
    for key, val in a.state_dict().items():  # running statistics updated alike
        if "running" in key:
            torch.testing.assert_close(val, b.state_dict()[key], rtol=1e-5, atol=1e-6)


def test_the_depth_frame_path_matches_revision_0() -> None:
    """Episode → prepare (back-projection) → forward, against the old point clouds and
    network, on depth frames with a foreground mask."""
    from features_helpers import make_episode

    t = 6
    episode = make_episode(0, t=t, size=48)  # depth with a foreground mask
    cam = next(iter(episode.cameras.values()))
    depth, mask = np.asarray(cam.depth), np.asarray(cam.segmentation)
    enc = PointNet2Encoder(SMALL)
    clouds = enc.prepare(episode, None, 0, t)
    old = np.stack(
        [ref.point_cloud(depth[i], mask[i], cam.intrinsics, SMALL.num_points) for i in range(t)]
    )
    np.testing.assert_array_equal(clouds[:, 0], old)
    x = torch.from_numpy(clouds[:, 0])
    enc.module = _module(SMALL, x)
    enc.trained_on = {"test": True}
    with torch.inference_mode():
        _close(torch.from_numpy(enc.forward(clouds[:, 0])), ref.reference_encode(enc.module, x))


@pytest.mark.skipif(importlib.util.find_spec("metaworld") is None, reason="metaworld absent")
def test_a_rendered_metaworld_depth_frame_matches_revision_0(tmp_path) -> None:
    from collage.envs.metaworld import GenerateConfig, generate_demos, gl, rendering_available

    ok, why = rendering_available()
    if not ok or os.environ.get("MUJOCO_GL") == gl.NO_RENDER:
        pytest.skip(f"no headless OpenGL here: {why}")
    from collage.data import open_dataset

    generate_demos(
        GenerateConfig(out=tmp_path, tasks=("reach",), demos=1, image_size=64, seed=3, workers=1)
    )
    cam = open_dataset(tmp_path)[0].cameras["corner"]
    x = torch.from_numpy(camera_clouds(cam, "corner", 0, 4, SMALL.num_points, False))
    assert x.abs().max() > 0.05  # a real foreground, not the empty cloud
    m = _module(SMALL, x)
    with torch.inference_mode():
        _close(m.encode(x), ref.reference_encode(m, x))


def test_revision_is_in_the_id() -> None:
    assert PointNet2Encoder.revision == 1
    assert PointNet2Encoder(SMALL).identity()["revision"] == 1
