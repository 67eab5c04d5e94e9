"""Tiny generated scenes for the feature and store tests (also run by the kill-9 worker).

A scene is a few coloured boxes on a textured table seen by a pinhole camera; a "view"
of it shifts the camera slightly and changes brightness, so an encoder worth its name
puts two views of one scene closer than two different scenes.
"""

from __future__ import annotations

import numpy as np

from collage.data.episode import Camera, Dataset, Episode, Provenance


def scene_frames(seed: int, t: int, size: int, shift: int = 0, gain: float = 1.0) -> np.ndarray:
    """`[t, size, size, 3]` uint8: the scene's boxes drifting right by one pixel a frame."""
    rng = np.random.default_rng(seed)
    _, xx = np.mgrid[0:size, 0:size]
    table = (rng.uniform(60, 120, 3) + 20 * np.sin(xx[..., None] / rng.uniform(2, 6))).astype(
        np.float32
    )
    boxes = [
        (
            rng.integers(0, size - size // 3, 2),
            rng.integers(size // 6, size // 3, 2),
            rng.uniform(0, 255, 3),
        )
        for _ in range(3)
    ]
    frames = np.empty((t, size, size, 3), dtype=np.uint8)
    for i in range(t):
        img = table.copy()
        for (y, x), (h, w), colour in boxes:
            x0 = x + i + shift
            img[max(0, y) : y + h, max(0, x0) : max(0, x0 + w)] = colour
        frames[i] = np.clip(img * gain, 0, 255).astype(np.uint8)
    return frames


def depth_and_mask(seed: int, t: int, size: int) -> tuple[np.ndarray, np.ndarray]:
    """A table plane at 1 m with a box of the scene's own size and height on it."""
    rng = np.random.default_rng(seed + 1000)
    depth = np.ones((t, size, size), dtype=np.float32)
    mask = np.zeros((t, size, size), dtype=np.uint8)
    y, x = rng.integers(2, size // 2, 2)
    h, w = rng.integers(size // 6, size // 2, 2)
    for i in range(t):
        depth[i, y : y + h, x + i // 2 : x + w + i // 2] = 1.0 - rng.uniform(0.05, 0.3)
        mask[i, y : y + h, x + i // 2 : x + w + i // 2] = 1
    return depth, mask


def intrinsics(size: int) -> np.ndarray:
    return np.array([[size, 0, size / 2], [0, size, size / 2], [0, 0, 1]], dtype=np.float32)


def make_episode(
    seed: int,
    t: int = 8,
    size: int = 32,
    *,
    cameras: int = 1,
    instruction: str | None = None,
    shift: int = 0,
    gain: float = 1.0,
) -> Episode:
    rng = np.random.default_rng(seed)
    cams = {}
    for c in range(cameras):
        depth, mask = depth_and_mask(seed, t, size)
        cams[f"cam{c}"] = Camera(
            rgb=scene_frames(seed, t, size, shift=shift + 2 * c, gain=gain),
            depth=depth,
            segmentation=mask,
            intrinsics=intrinsics(size),
            extrinsics=np.eye(4, dtype=np.float32),
        )
    key = f"ep{seed}"
    return Episode(
        key=key,
        instruction=instruction or f"task number {seed}",
        actions=rng.normal(size=(t, 4)).astype(np.float32),
        ee_pos=np.cumsum(rng.normal(size=(t, 3)), axis=0).astype(np.float32),
        low_dim={"joints": rng.normal(size=(t, 5)).astype(np.float32)},
        cameras=cams,
        provenance=Provenance(source="memory", episode_key=key, task=f"task{seed % 3}"),
    )


def make_dataset(
    n: int = 4, t: int = 8, size: int = 32, *, cameras: int = 1, seed0: int = 0
) -> Dataset:
    return Dataset(
        [make_episode(seed0 + i, t + i % 3, size, cameras=cameras) for i in range(n)], path="memory"
    )


def cosine(a: np.ndarray, b: np.ndarray) -> float:
    return float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b) + 1e-12))


def one_torch_thread():  # type: ignore[no-untyped-def]
    """Generator for an autouse fixture: torch on one thread while a module's tests run
    (much faster on a small shared machine; restored afterwards)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
