"""robomimic / LIBERO HDF5: write -> read round trips, folders, options, real Lift file."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from collage.data import (
    Camera,
    Episode,
    Provenance,
    ReaderOptions,
    episode_fingerprint,
    open_dataset,
    write_robomimic,
)
from collage.errors import UserError

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


def make_episode(
    i: int, t: int = 6, *, instruction: str = "pick up the cube", rich: bool = True
) -> Episode:
    rng = np.random.default_rng(i)
    cams = {
        "agentview": Camera(
            rgb=rng.integers(0, 256, (t, 8, 10, 3), dtype=np.uint8),
            depth=rng.random((t, 8, 10), dtype=np.float32) if rich else None,
            segmentation=rng.integers(0, 3, (t, 8, 10), dtype=np.uint8) if rich else None,
            intrinsics=np.eye(3) * (i + 1) if rich else None,
            extrinsics=np.eye(4) if rich else None,
        )
    }
    return Episode(
        key=f"ep{i}",
        instruction=instruction,
        actions=rng.standard_normal((t, 7)).astype(np.float32),
        ee_pos=rng.standard_normal((t, 3)).astype(np.float32),
        low_dim={"joint_pos": rng.standard_normal((t, 7)).astype(np.float32)},
        cameras=cams,
        provenance=Provenance(
            source="/src/x.hdf5",
            episode_key=f"demo_{i}",
            task="lift",
            start=2,
            end=None if i % 2 else 9,
        ),
        attrs={"success": bool(i % 2), "seed": i, "task_variation": "v1"},
    )


def assert_same(a: Episode, b: Episode) -> None:
    """b is a read back from a file written from a (its provenance gains a fingerprint)."""
    assert a.key == b.key
    assert a.instruction == b.instruction
    assert a.provenance is not None and b.provenance is not None
    assert dataclasses.replace(a.provenance, fingerprint="") == dataclasses.replace(
        b.provenance, fingerprint=""
    )
    assert b.provenance.fingerprint == (a.provenance.fingerprint or episode_fingerprint(a))
    assert a.attrs == b.attrs
    np.testing.assert_array_equal(a.actions, b.actions)
    assert b.actions.dtype == np.float32
    np.testing.assert_array_equal(a.ee_pos, b.ee_pos)
    assert a.low_dim.keys() == b.low_dim.keys()
    for k in a.low_dim:
        np.testing.assert_array_equal(a.low_dim[k], b.low_dim[k])
    assert a.cameras.keys() == b.cameras.keys()
    for name, ca in a.cameras.items():
        cb = b.cameras[name]
        for stream in ("rgb", "depth", "segmentation", "intrinsics", "extrinsics"):
            sa, sb = getattr(ca, stream), getattr(cb, stream)
            assert (sa is None) == (sb is None), stream
            if sa is not None:
                np.testing.assert_array_equal(np.asarray(sa), np.asarray(sb))
                assert np.asarray(sb).dtype == np.asarray(sa).dtype


def test_round_trip_exact(tmp_path: Path) -> None:
    eps = [make_episode(i, t=5 + i) for i in range(3)]
    out = write_robomimic(
        tmp_path / "out.hdf5", eps, env_meta={"env_name": "Lift", "type": 1, "env_kwargs": {}}
    )
    ds = open_dataset(out)
    assert ds.format == "robomimic-hdf5"
    assert len(ds) == 3
    for a, b in zip(eps, ds, strict=True):
        assert_same(a, b)
    with h5py.File(out) as f:
        data = f["data"]
        assert data.attrs["total"] == sum(len(e) for e in eps)
        assert json.loads(data.attrs["env_args"])["env_name"] == "Lift"
        problem = json.loads(data.attrs["problem_info"])
        assert problem == {"language_instruction": "pick up the cube", "problem_name": "lift"}
        demo = data["demo_1"]
        assert demo.attrs["num_samples"] == 6
        assert demo["obs/agentview_image"].chunks == (1, 8, 10, 3)
        assert demo["obs/agentview_image"].compression == "gzip"
        assert json.loads(demo.attrs["ep_meta"]) == {"lang": "pick up the cube", "task": "lift"}
        assert demo.attrs["end"] == -1 and data["demo_0"].attrs["end"] == 9


def test_fingerprint_stable_and_content_sensitive(tmp_path: Path) -> None:
    eps = [make_episode(i) for i in range(2)]
    a = open_dataset(write_robomimic(tmp_path / "a.hdf5", eps))
    b = open_dataset(write_robomimic(tmp_path / "b.hdf5", eps))
    assert a.fingerprint == b.fingerprint
    eps[1].actions[0, 0] += 1.0
    c = open_dataset(write_robomimic(tmp_path / "c.hdf5", eps))
    assert c.fingerprint != a.fingerprint


def test_mixed_instructions_no_problem_info_and_per_demo_language(tmp_path: Path) -> None:
    eps = [make_episode(0, instruction="open drawer"), make_episode(1, instruction="close it")]
    out = write_robomimic(tmp_path / "mixed.hdf5", eps, masks={"train": [0], "valid": [1]})
    with h5py.File(out) as f:
        assert "problem_info" not in f["data"].attrs
        assert list(f["mask/train"][:]) == [b"demo_0"]
    ds = open_dataset(out)
    assert [e.instruction for e in ds] == ["open drawer", "close it"]


def test_refuses_overwrite_and_leaves_nothing_half_written(tmp_path: Path) -> None:
    dst = tmp_path / "x.hdf5"
    write_robomimic(dst, [make_episode(0)])
    with pytest.raises(UserError, match="already exists"):
        write_robomimic(dst, [make_episode(1)])
    write_robomimic(dst, [make_episode(1)], overwrite=True)
    assert open_dataset(dst)[0].key == "ep1"
    bad = make_episode(2)
    bad.low_dim["joint_pos"] = bad.low_dim["joint_pos"][:3]
    with pytest.raises(UserError, match="steps"):
        write_robomimic(tmp_path / "y.hdf5", [make_episode(0), bad])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.hdf5"]


def _libero_file(path: Path, instruction: str, n_demos: int, t: int = 4) -> None:
    """A file in LIBERO's layout: problem_info, obs/agentview_rgb, obs/ee_pos."""
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["problem_info"] = json.dumps(
            {
                "problem_name": "libero_kitchen_tabletop_manipulation",
                "domain_name": "robosuite",
                "language_instruction": instruction,
            }
        )
        data.attrs["env_args"] = json.dumps({"env_name": "x", "type": 1, "env_kwargs": {}})
        for i in range(n_demos):
            g = data.create_group(f"demo_{i}")
            g.attrs["num_samples"] = t
            g.attrs["model_file"] = "<mujoco/>" * 100
            g.create_dataset("actions", data=np.full((t, 7), i, dtype=np.float64))
            obs = g.create_group("obs")
            img = np.zeros((t, 6, 4, 3), np.uint8)
            img[:, 0, 0] = 255  # marker at the stored top-left corner
            obs.create_dataset("agentview_rgb", data=img)
            obs.create_dataset("eye_in_hand_rgb", data=img)
            obs.create_dataset("ee_pos", data=np.ones((t, 3)))
            obs.create_dataset("joint_states", data=np.zeros((t, 7)))


def test_libero_folder_language_orientation_and_cameras(tmp_path: Path) -> None:
    root = tmp_path / "libero_90"
    root.mkdir()
    _libero_file(root / "KITCHEN_SCENE1_open_the_drawer_demo.hdf5", "open the drawer", 3)
    _libero_file(root / "LIVING_ROOM_SCENE2_pick_up_the_book_demo.hdf5", "pick up the book", 2)
    ds = open_dataset(root)
    assert len(ds) == 5
    assert ds.task_counts() == {"open the drawer": 3, "pick up the book": 2}
    ep = ds[3]
    assert ep.key == "LIVING_ROOM_SCENE2_pick_up_the_book_demo/demo_0"
    assert set(ep.cameras) == {"agentview", "eye_in_hand"}
    assert set(ep.low_dim) == {"joint_states"}
    assert "model_file" not in ep.attrs
    assert ep.cameras["agentview"].rgb[0][0, 0, 0] == 255
    up = open_dataset(root, image_orientation="rotate-180", cameras=("agentview",))
    frames = up[3].cameras["agentview"].rgb[np.array([2, 0])]
    assert frames.shape == (2, 6, 4, 3)
    assert frames[0, -1, -1, 0] == 255 and frames[0, 0, 0, 0] == 0
    assert set(up[3].cameras) == {"agentview"}
    flipped = open_dataset(root, image_orientation="flip-vertical")[0].cameras["agentview"].rgb[1]
    assert flipped[-1, 0, 0] == 255
    with pytest.raises(UserError, match="image_orientation"):
        open_dataset(root, image_orientation="upside-down")
    with pytest.raises(UserError, match="camera"):
        open_dataset(root, cameras=("wrist",))


def test_language_falls_back_to_file_name(tmp_path: Path) -> None:
    path = tmp_path / "stack_the_blocks_demo.hdf5"
    with h5py.File(path, "w") as f:
        g = f.create_group("data/demo_0")
        g.create_dataset("actions", data=np.zeros((3, 2)))
        g.create_dataset("obs/eef_pos", data=np.zeros((3, 3)))
    ep = open_dataset(path)[0]
    assert ep.instruction == "stack the blocks"
    assert ep.low_dim == {} and ep.cameras == {}


def test_many_files_keep_few_handles_open(tmp_path: Path) -> None:
    for k in range(12):
        write_robomimic(tmp_path / f"task_{k:02d}.hdf5", [make_episode(k, rich=False)])
    ds = open_dataset(tmp_path)
    assert len(ds) == 12
    frames = [ds[i].cameras["agentview"].rgb[0] for i in range(12)]
    assert all(f.shape == (8, 10, 3) for f in frames)
    source = ds._episodes._build.__self__  # the reader behind the lazy sequence
    assert len(source.handles._handles) <= 8


def test_real_robomimic_lift() -> None:
    path = SHARED / "robomimic_lift" / "test.hdf5"
    if not path.exists():
        pytest.skip(f"real data not present at {path} (needs ../shared/data beside the checkout)")
    ds = open_dataset(path, ReaderOptions())
    assert len(ds) == 10
    lengths = ds.lengths()
    assert lengths.min() == 44 and lengths.max() == 59
    assert ds.task_counts() == {"Lift": 10}  # env_args names it before the file name
    ep = ds[0]
    assert ep.actions.shape == (len(ep), 7) and ep.actions.dtype == np.float32
    assert ep.ee_pos.shape == (len(ep), 3)
    assert "robot0_eef_pos" not in ep.low_dim and "object" in ep.low_dim
    assert set(ep.cameras) == {"agentview", "robot0_eye_in_hand"}
    assert ep.cameras["agentview"].resolution == (84, 84)
    frame = ep.cameras["agentview"].rgb[5]
    assert frame.shape == (84, 84, 3) and frame.dtype == np.uint8 and frame.std() > 0


def test_segmentation_ids_keep_a_wide_integer_type(tmp_path: Path) -> None:
    ep = make_episode(0)
    ids = np.arange(6 * 8 * 10, dtype=np.int32).reshape(6, 8, 10) * 7  # ids beyond 255
    ep.cameras["agentview"].segmentation = ids
    back = open_dataset(write_robomimic(tmp_path / "seg.hdf5", [ep]))[0]
    seg = back.cameras["agentview"].segmentation
    assert seg is not None and seg.dtype == np.int32
    np.testing.assert_array_equal(np.asarray(seg), ids)


def test_an_image_stream_with_two_channels_in_one_episode_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import h5py

    from collage.cli import main

    path = write_robomimic(tmp_path / "x.hdf5", [make_episode(i) for i in range(3)])
    with h5py.File(path, "a") as f:
        rgb = f["data/demo_2/obs/agentview_image"][()]
        del f["data/demo_2/obs/agentview_image"]
        f["data/demo_2/obs"].create_dataset("agentview_image", data=rgb[..., :2])
    with pytest.raises(
        UserError,
        match=r"demo_2.*obs/agentview_image is an image stream "
        r"\[T, H, W, C\] with 2 channel\(s\)",
    ):
        open_dataset(path)
    assert main(["info", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "RGB needs 3" in err, err
