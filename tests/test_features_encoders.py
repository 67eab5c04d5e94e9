"""Encoders: registry and ids, offline models (load with no network, deterministic,
non-degenerate), the paper's loading paths, flow, point clouds and trained encoders."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from collage.data.episode import Camera, Dataset, Episode
from collage.errors import UserError
from collage.features import get_encoder, list_encoders, load_encoder
from collage.features.flow import FlowOptions, flow_inputs
from collage.features.shape import PointNetConfig, ball_query, farthest_points, point_cloud
from features_helpers import cosine, make_dataset, make_episode, one_torch_thread, scene_frames

TINY_FLOW = dict(
    size=32, width=8, token_dim=32, latent_dim=16, heads=2, layers=1, epochs=1, dis_preset="fast"
)
TINY_SHAPE = dict(
    num_points=64,
    sa1=(32, 0.4, 8),
    sa2=(8, 0.8, 8),
    width=0.25,
    embed_dim=32,
    decoder_points=32,
    epochs=1,
)


@pytest.fixture(autouse=True, scope="module")
def _one_thread():  # type: ignore[no-untyped-def]
    yield from one_torch_thread()


@pytest.fixture
def no_network(monkeypatch):  # type: ignore[no-untyped-def]
    """Any attempt to open a connection fails the test."""
    import socket

    def refuse(*args: object, **kwargs: object) -> None:
        raise AssertionError(f"network access attempted: {args}")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)


def _views_episode(key: str, frames: np.ndarray) -> Episode:
    t = len(frames)
    return Episode(
        key=key,
        instruction="x",
        actions=np.zeros((t, 2), np.float32),
        ee_pos=np.zeros((t, 3), np.float32),
        cameras={"c": Camera(rgb=frames)},
    )


# -- registry ---------------------------------------------------------------------


def test_registry_defaults_and_errors() -> None:
    from collage.modalities import FAMILIES, MODALITIES

    infos = list_encoders()
    defaults = {e.family: e.name for e in infos if e.default}
    # Each family's declared default is a registered encoder of that family; each
    # modality's encoder is one of its family's.
    assert defaults == {f.name: f.encoder for f in FAMILIES.values()}
    for m in MODALITIES.values():
        assert any(e.family == m.family and e.name == m.encoder for e in infos), m.name
    assert all(e.summary for e in infos)
    assert {e.name for e in infos} >= {"dinov2", "openai-ada-002", "fr-vae"}
    with pytest.raises(UserError, match="unknown encoder family"):
        get_encoder("smell")
    with pytest.raises(UserError, match="not a visual encoder"):
        get_encoder("visual", "minilm")
    with pytest.raises(UserError, match="unknown key 'image_sise'"):
        get_encoder("visual", image_sise=64)
    with pytest.raises(UserError, match="image_size"):
        get_encoder("visual", image_size=8)
    with pytest.raises(UserError, match="method"):
        get_encoder("motion", method="lucas-kanade")


# -- visual -----------------------------------------------------------------------


def test_efficientnet_offline_deterministic_and_discriminative(no_network) -> None:
    enc = get_encoder("visual", image_size=64)
    assert enc.dim == 1280 and enc.id == get_encoder("visual", image_size=64).id
    assert enc.id != get_encoder("visual", image_size=96).id  # config is in the id
    a = _views_episode("a", scene_frames(1, 2, 80))
    a2 = _views_episode("a2", scene_frames(1, 2, 80, shift=2, gain=0.9))  # another view
    b = _views_episode("b", scene_frames(2, 2, 80))
    va, va2, vb = (enc.encode_episode(e) for e in (a, a2, b))
    assert va.shape == (2, 1280) and va.dtype == np.float32
    np.testing.assert_array_equal(va, enc.encode_episode(a))  # deterministic
    np.testing.assert_allclose(enc.encode_frames(scene_frames(1, 2, 80)), va, atol=1e-6)
    assert np.isfinite(va).all() and va.std() > 1e-3  # non-degenerate
    assert cosine(va[0], va2[0]) > cosine(va[0], vb[0])


def test_dinov2_without_weights_says_how_to_supply_them(tmp_path, no_network) -> None:
    with pytest.raises(UserError, match="--local-dir DIR"):
        get_encoder("visual", "dinov2")
    with pytest.raises(UserError, match="save_pretrained"):
        get_encoder("visual", "dinov2", model=str(tmp_path / "nothing-here"))


def test_dinov2_loads_a_saved_model_folder(tmp_path, no_network) -> None:
    import torch
    from transformers import Dinov2Config, Dinov2Model

    torch.manual_seed(0)
    cfg = Dinov2Config(
        hidden_size=32,
        num_hidden_layers=1,
        num_attention_heads=2,
        intermediate_size=64,
        patch_size=8,
        image_size=32,
    )
    Dinov2Model(cfg).save_pretrained(tmp_path / "dino")
    enc = get_encoder("visual", "dinov2", model=str(tmp_path / "dino"), image_size=32)
    assert enc.dim == 32
    ep = _views_episode("a", scene_frames(3, 3, 48))
    v = enc.encode_episode(ep)
    assert v.shape == (3, 32) and np.isfinite(v).all() and v.std() > 0
    # Mean over CLS + patch tokens, as the paper.
    x = torch.from_numpy(enc.prepare(ep, None, 0, 3)[:, 0])
    with torch.no_grad():
        ref = enc.module(pixel_values=x).last_hidden_state.mean(1).numpy()
    np.testing.assert_allclose(v, ref, rtol=1e-5, atol=1e-6)


def test_multi_camera_rows_are_averaged() -> None:
    enc = get_encoder("visual", image_size=32)
    ep = make_episode(5, t=3, size=32, cameras=2)
    both = enc.encode_episode(ep)
    each = [enc.encode_episode(ep, [c]) for c in ("cam0", "cam1")]
    np.testing.assert_allclose(both, (each[0] + each[1]) / 2, rtol=1e-5, atol=1e-6)
    with pytest.raises(UserError, match="--embed-camera wrist"):
        enc.encode_episode(ep, ["wrist"])


# -- language ---------------------------------------------------------------------


def test_minilm_offline_deterministic_and_semantic(no_network) -> None:
    enc = get_encoder("language")
    assert enc.per_episode and enc.dim == 384
    v = enc.encode_texts(["pick up the red cup", "grab the red mug", "open the top drawer"])
    assert v.shape == (3, 384) and v.dtype == np.float32
    np.testing.assert_array_equal(
        v, enc.encode_texts(["pick up the red cup", "grab the red mug", "open the top drawer"])
    )
    assert cosine(v[0], v[1]) > cosine(v[0], v[2])
    ep = make_episode(0, instruction="pick up the red cup")
    np.testing.assert_allclose(enc.encode_episode(ep), v[:1], atol=1e-6)


def test_openai_needs_a_key_and_caches_answers(monkeypatch, tmp_path) -> None:
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    enc = get_encoder("language", "openai-ada-002", cache_dir=str(tmp_path), dim=4)
    with pytest.raises(UserError, match="OPENAI_API_KEY"):
        enc.encode_texts(["hello"])
    # The cache: a second encoder sees the first one's answers without calling the API.
    calls: list[list[str]] = []

    def answer(texts: list[str]) -> np.ndarray:
        calls.append(texts)
        return np.array([[len(t), 1, 2, 3] for t in texts], dtype=np.float32)

    monkeypatch.setattr(enc, "request", answer)
    out = enc.encode_texts(["ab", "abc", "ab"])
    assert calls == [["ab", "abc"]] and out[:, 0].tolist() == [2, 3, 2]
    again = get_encoder("language", "openai-ada-002", cache_dir=str(tmp_path), dim=4)
    monkeypatch.setattr(again, "request", lambda texts: pytest.fail("API called"))
    np.testing.assert_array_equal(again.encode_texts(["abc", "ab"]), out[[1, 0]])
    assert again.id == get_encoder("language", "openai-ada-002", dim=4).id


# -- motion -----------------------------------------------------------------------


def test_dis_flow_follows_motion_and_clips_at_the_end() -> None:
    ep = _views_episode("m", scene_frames(4, 8, 64))  # boxes move +1 px per frame
    opts = FlowOptions(offset=5, size=64, method="dis")
    flow = flow_inputs(ep, None, 0, 8, opts)
    assert flow.shape == (8, 1, 2, 64, 64)
    moving = np.abs(flow[0, 0, 0]) > 1  # percent of the side; 5 px of 64 is 7.8%
    assert moving.any() and np.median(flow[0, 0, 0][moving]) > 4
    # i + j is clipped at the last frame; the last frame repeats the flow into it rather
    # than a zero field that every episode's last frame would share.
    np.testing.assert_array_equal(flow[7], flow[6])
    assert np.abs(flow[7]).max() > 0
    # Chunked preparation gives the same flow as one call (frames beyond the chunk load,
    # and a chunk holding only the last frame loads the one before it).
    np.testing.assert_array_equal(flow_inputs(ep, None, 2, 4, opts), flow[2:4])
    np.testing.assert_array_equal(flow_inputs(ep, None, 7, 8, opts), flow[7:8])
    far = flow_inputs(ep, None, 0, 8, dataclasses.replace(opts, method="farneback"))
    assert far.shape == flow.shape and np.abs(far).max() > 0


def test_raft_without_torchvision_is_a_clear_error() -> None:
    with pytest.raises(UserError, match="torchvision"):
        get_encoder("motion", method="raft")


def test_flow_autoencoder_trains_saves_and_loads(tmp_path) -> None:
    ds = make_dataset(3, t=8, size=32)
    enc = get_encoder("motion", **TINY_FLOW)
    with pytest.raises(UserError, match="not trained"):
        enc.encode_episode(ds[0])
    untrained_id = enc.id
    enc.fit(ds, batch_size=8, progress=False)
    assert enc.id != untrained_id
    assert enc.trained_on["data_fingerprint"] == ds.fingerprint_of(enc.reads())
    v = enc.encode_episode(ds[0])
    assert v.shape == (8, 16) and np.isfinite(v).all() and v.std() > 0
    # Deterministic training: same seed, same data → same weights and id.
    twin = get_encoder("motion", **TINY_FLOW).fit(ds, batch_size=8, progress=False)
    assert twin.id == enc.id
    other_seed = get_encoder("motion", **{**TINY_FLOW, "seed": 1}).fit(
        ds, batch_size=8, progress=False
    )
    assert other_seed.id != enc.id
    path = enc.save(tmp_path / "flow.pt")
    with pytest.raises(UserError, match="already exists"):
        enc.save(path)
    loaded = load_encoder(path)
    assert loaded.id == enc.id
    np.testing.assert_array_equal(loaded.encode_episode(ds[0]), v)


def test_flowretrieval_vae_trains() -> None:
    ds = make_dataset(2, t=6, size=32)
    enc = get_encoder("motion", "fr-vae", size=32, width=8, latent_dim=8, epochs=1)
    enc.fit(ds, batch_size=4, progress=False)
    v = enc.encode_episode(ds[1])
    assert v.shape == (len(ds[1]), 8) and np.isfinite(v).all() and v.std() > 0


# -- shape ------------------------------------------------------------------------


def test_point_cloud_backprojects_the_foreground() -> None:
    depth = np.full((8, 8), 2.0, np.float32)
    mask = np.zeros((8, 8), np.uint8)
    mask[2:4, 2:6] = 1
    depth[0, 0] = np.nan  # invalid depth is skipped
    k = np.array([[4.0, 0, 4], [0, 4.0, 4], [0, 0, 1]])
    pts = point_cloud(depth, mask, k, 16)
    assert pts.shape == (16, 3) and np.allclose(pts.mean(0), 0, atol=1e-6)
    # Foreground x spans pixels 2..5 → (u - 4) * 2 / 4 ∈ [-1, 0.5]: a 1.5 m wide extent.
    assert np.isclose(np.ptp(pts[:, 0]), 1.5) and np.isclose(np.ptp(pts[:, 2]), 0)
    np.testing.assert_array_equal(pts, point_cloud(depth, mask, k, 16))
    unit = point_cloud(depth, mask, k, 16, normalize=True)
    assert np.isclose(np.linalg.norm(unit, axis=1).max(), 1)
    assert not point_cloud(depth, np.zeros_like(mask), k, 4).any()


def test_sampling_and_grouping_helpers() -> None:
    import torch

    xyz = torch.tensor([[[0.0, 0, 0], [0.1, 0, 0], [5, 0, 0], [0, 5, 0]]])
    idx = farthest_points(xyz, 3)
    assert idx[0, 0] == 0 and set(idx[0].tolist()) == {0, 2, 3}
    nb = ball_query(xyz, xyz[:, :1], 0.5, 3)
    assert nb[0, 0].tolist() == [0, 1, 0]  # two in range, padded with the first


def test_pointnet_autoencoder_and_checkpoint(tmp_path) -> None:
    import torch

    ds = make_dataset(2, t=6, size=32)
    enc = get_encoder("shape", **TINY_SHAPE)
    assert enc.trainable and enc.metadata()["weights_source"].startswith("autoencoder")
    enc.fit(ds, batch_size=6, progress=False)
    v = enc.encode_episode(ds[0])
    assert v.shape == (6, 32) and np.isfinite(v).all() and v.std() > 0
    # A classifier state dict ("model_state_dict", as the PyTorch port saves it) loads.
    state = {k: t for k, t in enc.module.state_dict().items() if not k.startswith("decoder.")}
    state["fc3.weight"] = torch.zeros(40, 32)  # the classifier layer is ignored
    torch.save({"model_state_dict": state}, tmp_path / "modelnet.pth")
    pre = get_encoder("shape", **TINY_SHAPE, checkpoint=str(tmp_path / "modelnet.pth"))
    assert pre.ready and pre.metadata()["weights_source"] == "checkpoint"
    np.testing.assert_allclose(pre.encode_episode(ds[0]), v, atol=1e-6)
    with pytest.raises(UserError, match="checkpoint"):
        pre.fit(ds)
    torch.save({"model_state_dict": {"nope": torch.zeros(1)}}, tmp_path / "bad.pth")
    with pytest.raises(UserError, match="not a PointNet"):
        get_encoder("shape", **TINY_SHAPE, checkpoint=str(tmp_path / "bad.pth"))
    with pytest.raises(UserError, match="no such file"):
        get_encoder("shape", checkpoint=str(tmp_path / "missing.pth"))
    assert PointNetConfig().num_points == 1024 and PointNetConfig().embed_dim == 256


def test_shape_needs_depth() -> None:
    enc = get_encoder("shape", **TINY_SHAPE)
    ep = _views_episode("rgb-only", scene_frames(0, 2, 16))
    with pytest.raises(UserError, match="depth"):
        enc.prepare(ep, None, 0, 2)


# -- behaviour retrieval baseline -------------------------------------------------


def test_behavior_retrieval_vae(tmp_path) -> None:
    ds = make_dataset(3, t=8)
    enc = get_encoder("state", hidden=16, latent_dim=8, epochs=2)
    enc.fit(ds, batch_size=8, progress=False)
    assert enc.config.input_dim == 3 + 5 + 4  # ee_pos + joints + action
    v = enc.encode_episode(ds[0])
    assert v.shape == (8, 8) and np.isfinite(v).all() and v.std() > 0
    loaded = load_encoder(enc.save(tmp_path / "br.pt"))
    np.testing.assert_array_equal(loaded.encode_episode(ds[0]), v)
    assert type(loaded).load(tmp_path / "br.pt").id == enc.id
    with pytest.raises(UserError, match="not a fr-vae"):
        type(get_encoder("motion", "fr-vae")).load(tmp_path / "br.pt")
    with pytest.raises(UserError, match="no low-dim"):
        get_encoder("state", state_keys=["gripper"]).fit(ds, progress=False)
    lone = Dataset([make_episode(9)])
    lone[0].low_dim["extra"] = np.zeros((8, 2), np.float32)
    with pytest.raises(UserError, match="built for"):
        loaded.encode_episode(lone[0])


def test_ill_typed_options_are_named_user_errors() -> None:
    for modality, options, message in [
        ("visual", {"image_size": "big"}, "image_size: expected an integer, got 'big'"),
        ("visual", {"channels_last": 1}, "channels_last: expected true or false"),
        ("language", {"model": 3}, "model: expected a string"),
        ("shape", {"sa1": 3}, "sa1: expected a list"),
        ("state", {"state_keys": "qpos"}, "state_keys: expected a list"),
    ]:
        with pytest.raises(UserError, match=message):
            get_encoder(modality, **options)
    assert get_encoder("shape", **{**TINY_SHAPE, "sa1": [32, 0.4, 8], "width": 1}).config


# -- devices ----------------------------------------------------------------------

# Every torch encoder: (family, name, tiny options); the trainable ones are fitted.
_DEVICE_CASES = [
    ("visual", "efficientnet-lite0", dict(image_size=32)),
    ("motion", "flow-ae", TINY_FLOW),
    ("motion", "fr-vae", dict(size=32, width=8, latent_dim=8, epochs=1)),
    ("shape", "pointnet2", TINY_SHAPE),
    ("state", "br-vae", dict(hidden=16, latent_dim=8, epochs=1)),
    ("language", "minilm", {}),
]


def _tiny_dinov2(folder) -> str:  # type: ignore[no-untyped-def]
    import torch
    from transformers import Dinov2Config, Dinov2Model

    torch.manual_seed(0)
    cfg = Dinov2Config(
        hidden_size=32,
        num_hidden_layers=1,
        num_attention_heads=2,
        intermediate_size=64,
        patch_size=8,
        image_size=32,
    )
    Dinov2Model(cfg).save_pretrained(folder)
    return str(folder)


def _on(device: str, family: str, name: str, options: dict, ds: Dataset, tmp_path):  # type: ignore[no-untyped-def]
    """The encoder built, fitted (when trainable) and reloaded on `device`; its vectors."""
    enc = get_encoder(family, name, device=device, **options)
    if enc.trainable:
        enc.fit(ds, batch_size=4, progress=False)
        enc = load_encoder(
            enc.save(tmp_path / f"{name}-{device}.pt", overwrite=True), device=device
        )
    return enc, np.concatenate([enc.encode_episode(ep) for ep in ds])


@pytest.mark.parametrize(
    ("family", "name", "options"), _DEVICE_CASES, ids=[c[1] for c in _DEVICE_CASES]
)
def test_every_encoder_embeds_and_fits_on_the_device_it_is_given(
    family, name, options, tmp_path, no_network
) -> None:  # type: ignore[no-untyped-def]
    ds = make_dataset(2, t=6, size=32)
    enc, v = _on("cpu", family, name, options, ds, tmp_path)
    assert enc.device == "cpu" and np.isfinite(v).all() and v.std() > 0
    module = enc.model if name == "minilm" else enc.module
    assert {p.device.type for p in module.parameters()} == {"cpu"}
    # The same model built without a device gives the same vectors: one code path.
    plain = get_encoder(family, name, **options)
    if plain.trainable:
        plain.fit(ds, batch_size=4, progress=False)
    assert plain.id == enc.id
    np.testing.assert_array_equal(np.concatenate([plain.encode_episode(e) for e in ds]), v)


def test_dinov2_runs_on_the_device_it_is_given(tmp_path, no_network) -> None:
    folder = _tiny_dinov2(tmp_path / "dino")
    ep = _views_episode("a", scene_frames(3, 3, 48))
    enc = get_encoder("visual", "dinov2", device="cpu", model=folder, image_size=32)
    plain = get_encoder("visual", "dinov2", model=folder, image_size=32)
    assert enc.device == "cpu" and enc.id == plain.id
    np.testing.assert_array_equal(enc.encode_episode(ep), plain.encode_episode(ep))


def test_a_missing_cuda_device_is_one_line(monkeypatch) -> None:
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(
        UserError,
        match=r"encoder flow-ae: device: 'cuda' but no CUDA device "
        r"is visible here",
    ):
        get_encoder("motion", device="cuda", **TINY_FLOW)
    with pytest.raises(UserError, match=r"must be 'cpu' or 'cuda\[:N\]', got 'gpu'"):
        get_encoder("visual", device="gpu", image_size=32)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    with pytest.raises(UserError, match=r"'cuda:1' but this machine has 1 CUDA device"):
        get_encoder("language", device="cuda:1")


def test_host_staging_on_the_cpu_is_the_array_itself() -> None:
    from collage.devices import HostStaging, ieee_fp32

    x = np.arange(12, dtype=np.float32).reshape(3, 4)
    t = HostStaging("cpu")(x)
    assert t.data_ptr() == x.ctypes.data  # no copy on the CPU
    with ieee_fp32("cpu"):  # nothing to switch off on the CPU
        np.testing.assert_array_equal(t.numpy(), x)


def _cuda() -> bool:
    import torch

    return torch.cuda.is_available()


@pytest.mark.skipif(not _cuda(), reason="needs a CUDA device")
@pytest.mark.parametrize(
    ("family", "name", "options"), _DEVICE_CASES, ids=[c[1] for c in _DEVICE_CASES]
)
def test_on_cuda_every_encoder_agrees_with_the_cpu(family, name, options, tmp_path) -> None:  # type: ignore[no-untyped-def]
    import torch

    ds = make_dataset(2, t=6, size=32)
    enc, v = _on("cuda", family, name, options, ds, tmp_path)
    module = enc.model if name == "minilm" else enc.module
    assert {p.device.type for p in module.parameters()} == {"cuda"}
    assert torch.backends.cudnn.allow_tf32  # restored after the encoder switched it off
    if not enc.trainable:  # same weights: the floats differ by summation order only
        _, ref = _on("cpu", family, name, options, ds, tmp_path)
        np.testing.assert_allclose(v, ref, rtol=1e-3, atol=1e-4)
    assert np.isfinite(v).all() and v.std() > 0
