"""Simulator `states` through the writer and reader; intrinsics that follow the frames."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest

from collage.data import Camera, Episode, ReaderOptions, open_dataset, write_robomimic
from collage.data.options import ORIENTATIONS, orient, orient_intrinsics
from collage.errors import UserError


def _episode(t: int = 5, states: bool = True) -> Episode:
    rng = np.random.default_rng(0)
    return Episode(
        key="ep0",
        instruction="open the drawer",
        actions=rng.standard_normal((t, 7)).astype(np.float32),
        ee_pos=rng.standard_normal((t, 3)).astype(np.float32),
        cameras={
            "agentview": Camera(
                rgb=rng.integers(0, 256, (t, 6, 8, 3), dtype=np.uint8),
                depth=rng.uniform(0.5, 2.0, (t, 6, 8)).astype(np.float32),
                intrinsics=np.array([[7.0, 0.0, 3.5], [0.0, -7.0, 2.5], [0.0, 0.0, 1.0]]),
            )
        },
        states=rng.standard_normal((t, 11)) if states else None,
    )


def test_states_round_trip_at_full_precision(tmp_path: Path) -> None:
    ep = _episode()
    path = write_robomimic(tmp_path / "s.hdf5", [ep, _episode(states=False)])
    back = open_dataset(path)
    assert back[0].states.dtype == np.float64 and np.array_equal(back[0].states, ep.states)
    assert back[1].states is None
    with h5py.File(path, "r") as f:
        assert f["data/demo_0/states"].shape == (5, 11) and "states" not in f["data/demo_1"]


def test_states_of_the_wrong_length_are_refused(tmp_path: Path) -> None:
    ep = _episode()
    ep.states = ep.states[:3]
    with pytest.raises(UserError, match="states must be"):
        write_robomimic(tmp_path / "w.hdf5", [ep])
    assert not (tmp_path / "w.hdf5").exists()
    path = write_robomimic(tmp_path / "ok.hdf5", [_episode()])
    with h5py.File(path, "a") as f:
        del f["data/demo_0/states"]
        f["data/demo_0/states"] = np.zeros((4, 11))
    with pytest.raises(UserError, match="states has shape"):
        open_dataset(path)


def test_non_finite_states_are_refused_like_actions(tmp_path: Path) -> None:
    ep = _episode()
    ep.states[2, 4] = np.nan
    with pytest.raises(UserError, match=r"states is nan at index \[2, 4\]"):
        write_robomimic(tmp_path / "nan.hdf5", [ep])
    assert not (tmp_path / "nan.hdf5").exists()
    path = write_robomimic(tmp_path / "ok.hdf5", [_episode()])
    with h5py.File(path, "a") as f:
        f["data/demo_0/states"][3, 0] = np.inf
    ds = open_dataset(path)
    with pytest.raises(UserError, match=r"episode .*: states is inf at index \[3, 0\]"):
        ds[0]


@pytest.mark.parametrize("orientation", ORIENTATIONS)
def test_back_projection_does_not_depend_on_orientation(orientation: str) -> None:
    """Points from (frames, K) equal points from (orient(frames), orient_intrinsics(K))."""
    h, w = 6, 8
    depth = np.random.default_rng(1).uniform(0.5, 2.0, (h, w))
    k = np.array([[9.0, 0.0, 3.1], [0.0, 8.0, 2.7], [0.0, 0.0, 1.0]])

    def points(d: np.ndarray, kk: np.ndarray) -> np.ndarray:
        v, u = np.mgrid[0:h, 0:w]
        pix = np.stack([u.ravel() * d.ravel(), v.ravel() * d.ravel(), d.ravel()])
        return (np.linalg.inv(kk) @ pix).T

    turned = orient(depth, orientation, single=True)
    a = points(depth, k)
    b = points(turned, orient_intrinsics(k, orientation, h, w))
    assert np.allclose(np.sort(a, axis=0), np.sort(b, axis=0))
    # ...pixel by pixel: the pixel a frame moved to projects to the same point.
    idx = orient(np.arange(h * w).reshape(h, w), orientation, single=True).ravel()
    assert np.allclose(b, a[idx])


def test_reader_turns_intrinsics_with_the_frames(tmp_path: Path) -> None:
    path = write_robomimic(tmp_path / "k.hdf5", [_episode()])
    stored = _episode().cameras["agentview"].intrinsics
    for orientation in ORIENTATIONS:
        cam = open_dataset(path, ReaderOptions(image_orientation=orientation))[0].cameras[
            "agentview"
        ]
        assert np.allclose(cam.intrinsics, orient_intrinsics(stored, orientation, 6, 8))
    up = open_dataset(path, ReaderOptions(image_orientation="flip-vertical"))[0]
    assert up.cameras["agentview"].intrinsics[1, 1] == 7.0  # the stored fy < 0 flipped back
