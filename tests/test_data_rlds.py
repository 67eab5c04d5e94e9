"""RLDS / TFDS without TensorFlow: the real Bridge shard, synthetic shards, bad shards."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from collage.data import open_dataset
from collage.data.tfexample import decode_numeric, encode_example, parse_example
from collage.data.tfrecord import crc32c, iter_records, write_record
from collage.errors import UserError

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
BRIDGE = SHARED / "bridge_rlds"


def _tensor(dims: list[int], dtype: str = "float32") -> dict:
    return {
        "pythonClassName": "tensorflow_datasets.core.features.tensor_feature.Tensor",
        "tensor": {
            "shape": {"dimensions": [str(d) for d in dims]},
            "dtype": dtype,
            "encoding": "none",
        },
    }


def _image(h: int, w: int) -> dict:
    return {
        "pythonClassName": "tensorflow_datasets.core.features.image_feature.Image",
        "image": {
            "shape": {"dimensions": [str(h), str(w), "3"]},
            "dtype": "uint8",
            "encodingFormat": "png",
        },
    }


def _dict(features: dict) -> dict:
    return {
        "pythonClassName": "tensorflow_datasets.core.features.features_dict.FeaturesDict",
        "featuresDict": {"features": features},
    }


def droid_like_spec() -> dict:
    """DROID's key names: cartesian_position (xyz + euler), exterior/wrist cameras."""
    steps = _dict(
        {
            "action": _tensor([7]),
            "is_first": _tensor([], "bool"),
            "language_instruction": {
                "pythonClassName": "tensorflow_datasets.core.features.text_feature.Text",
                "text": {},
            },
            "observation": _dict(
                {
                    "cartesian_position": _tensor([6]),
                    "gripper_position": _tensor([1]),
                    "exterior_image_1_left": _image(8, 12),
                    "wrist_image_left": _image(8, 12),
                }
            ),
        }
    )
    meta = _dict(
        {
            "file_path": {
                "pythonClassName": "tensorflow_datasets.core.features.text_feature.Text",
                "text": {},
            },
            "episode_id": _tensor([], "int32"),
        }
    )
    return _dict(
        {
            "steps": {
                "pythonClassName": "tensorflow_datasets.core.features.dataset_feature.Dataset",
                "sequence": {"feature": steps, "length": "-1"},
            },
            "episode_metadata": meta,
        }
    )


def frame(v: int) -> np.ndarray:
    img = np.zeros((8, 12, 3), np.uint8)
    img[..., 0] = v  # red channel: checks RGB order after cv2's BGR decode
    img[0, 0] = (0, 255, 0)
    return img


def png(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    assert ok
    return buf.tobytes()


def droid_episode(i: int, t: int, *, short_obs: bool = False) -> bytes:
    n_obs = t - 1 if short_obs else t
    return encode_example(
        {
            "steps/action": np.arange(t * 7, dtype=np.float32) + i,
            "steps/is_first": np.array([1] + [0] * (t - 1)),
            "steps/language_instruction": [f"task {i % 2}".encode()] * t,
            "steps/observation/cartesian_position": np.tile(
                np.array([i, 1, 2, 3, 4, 5], np.float32), n_obs
            ),
            "steps/observation/gripper_position": np.zeros(t, np.float32),
            "steps/observation/exterior_image_1_left": [png(frame(10 * k)) for k in range(t)],
            "steps/observation/wrist_image_left": [png(frame(5)) for _ in range(t)],
            "episode_metadata/file_path": [f"/raw/{i}.h5".encode()],
            "episode_metadata/episode_id": np.array([i - 2]),
        }
    )


def make_rlds(root: Path, episodes: list[bytes], split: str = "train") -> Path:
    root.mkdir(parents=True, exist_ok=True)
    (root / "features.json").write_text(json.dumps(droid_like_spec()))
    (root / "dataset_info.json").write_text(json.dumps({"name": "droid_like"}))
    with open(root / f"droid_like-{split}.tfrecord-00000-of-00001", "wb") as f:
        for ep in episodes:
            write_record(f, ep)
    return root


def test_crc32c_known_value() -> None:
    assert crc32c(b"123456789") == 0xE3069283


def test_example_round_trip_negative_ints() -> None:
    buf = encode_example(
        {"a": np.array([-3, 0, 2**40]), "b": [b"x", b""], "c": np.array([1.5], np.float32)}
    )
    feats = parse_example(buf)
    a = feats["a"]
    assert list(decode_numeric(a.kind, [buf[s:e] for s, e in a.spans], a.wires)) == [-3, 0, 2**40]
    assert [buf[s:e] for s, e in feats["b"].spans] == [b"x", b""]
    assert feats["c"].count() == 1


def test_synthetic_droid_layout(tmp_path: Path) -> None:
    root = make_rlds(tmp_path / "droid", [droid_episode(i, 3 + i) for i in range(4)])
    ds = open_dataset(root)
    assert ds.format == "rlds" and len(ds) == 4
    assert list(ds.lengths()) == [3, 4, 5, 6]
    assert ds.task_counts() == {"task 0": 2, "task 1": 2}
    ep = ds[2]
    assert ep.key == "droid_like-train.tfrecord-00000-of-00001/2"
    np.testing.assert_array_equal(ep.actions, (np.arange(35, dtype=np.float32) + 2).reshape(5, 7))
    np.testing.assert_array_equal(ep.ee_pos, np.tile([2, 1, 2], (5, 1)))
    assert set(ep.low_dim) == {"cartesian_position", "gripper_position"}
    assert ep.attrs == {"file_path": "/raw/2.h5", "episode_id": 0}
    assert set(ep.cameras) == {"exterior_image_1_left", "wrist_image_left"}
    frames = ep.cameras["exterior_image_1_left"].rgb[np.array([4, 1])]
    np.testing.assert_array_equal(frames[0], frame(40))
    np.testing.assert_array_equal(frames[1], frame(10))
    flipped = open_dataset(root, image_orientation="flip-vertical")[2]
    np.testing.assert_array_equal(flipped.cameras["wrist_image_left"].rgb[0], frame(5)[::-1])
    only = open_dataset(root, cameras=("wrist_image_left",), split="train")
    assert set(only[0].cameras) == {"wrist_image_left"}
    with pytest.raises(UserError, match="split"):
        open_dataset(root, split="val")


def test_bad_shards(tmp_path: Path) -> None:
    good = make_rlds(tmp_path / "good", [droid_episode(i, 3) for i in range(2)])
    shard = next(good.glob("*.tfrecord*"))
    data = shard.read_bytes()

    trunc = make_rlds(tmp_path / "trunc", [])
    (next(trunc.glob("*.tfrecord*"))).write_bytes(data[:-10])
    with pytest.raises(UserError, match="truncated"):
        open_dataset(trunc)

    corrupt = make_rlds(tmp_path / "corrupt", [])
    flipped = bytearray(data)
    flipped[100] ^= 0xFF
    (next(corrupt.glob("*.tfrecord*"))).write_bytes(bytes(flipped))
    with pytest.raises(UserError, match="corrupt"):
        open_dataset(corrupt)

    short = make_rlds(tmp_path / "short", [droid_episode(0, 4, short_obs=True)])
    with pytest.raises(UserError, match="differ in length"):
        open_dataset(short)

    empty = make_rlds(tmp_path / "empty", [])
    with pytest.raises(UserError, match="no episodes"):
        open_dataset(empty)

    no_action = make_rlds(tmp_path / "noact", [droid_episode(0, 3)])
    spec = droid_like_spec()
    del spec["featuresDict"]["features"]["steps"]["sequence"]["feature"]["featuresDict"][
        "features"
    ]["action"]
    (no_action / "features.json").write_text(json.dumps(spec))
    with pytest.raises(UserError, match="missing required key"):
        open_dataset(no_action)


def test_real_bridge_shard() -> None:
    if not BRIDGE.exists():
        pytest.skip(f"real data not present at {BRIDGE} (needs ../shared/data beside the checkout)")
    ds = open_dataset(BRIDGE)
    assert len(ds) == 25
    assert set(ds.lengths()) == {10}
    assert ds.task_counts() == {
        "put carrot on plate": 8,
        "put cup from counter or drying rack into sink": 6,
        "turn lever vertical to front": 6,
        "flip pot upright which is in sink": 5,
    }
    ep = ds[0]
    assert ep.actions.shape == (10, 7) and ep.actions.dtype == np.float32
    assert ep.low_dim["state"].shape == (10, 7)
    np.testing.assert_array_equal(ep.ee_pos, ep.low_dim["state"][:, :3])
    assert set(ep.cameras) == {"image_0", "image_1", "image_2", "image_3"}
    for cam in ep.cameras.values():
        assert cam.resolution == (64, 64)
    img0 = ep.cameras["image_0"].rgb[np.arange(10)]
    assert img0.shape == (10, 64, 64, 3) and img0.dtype == np.uint8 and img0.std() > 10
    assert ep.cameras["image_3"].rgb[0].max() < 10  # image_3 is black in this sample
    assert sum(1 for _ in iter_records(next(BRIDGE.glob("*.tfrecord*")))) == 25


def test_a_huge_record_length_with_a_valid_crc_is_refused_before_reading(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import struct

    from collage.cli import main
    from collage.data.tfrecord import masked_crc32c

    root = make_rlds(tmp_path / "huge", [droid_episode(0, 3)])
    shard = next(root.glob("*.tfrecord*"))
    header = struct.pack("<Q", 2**60)
    shard.write_bytes(shard.read_bytes() + header + struct.pack("<I", masked_crc32c(header)))
    with pytest.raises(UserError, match=r"record 1 says 1152921504606846976 bytes, the file has 0"):
        list(iter_records(shard))
    assert main(["info", str(root)]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err


def make_split_rlds(root: Path, splits: dict[str, int], declared: list[str]) -> Path:
    """An RLDS folder with `splits[name]` episodes in one shard per split."""
    make_rlds(root, [])
    next(root.glob("*.tfrecord*")).unlink()
    info = {"name": "droid_like", "splits": [{"name": n, "shardLengths": ["1"]} for n in declared]}
    (root / "dataset_info.json").write_text(json.dumps(info))
    for split, n in splits.items():
        with open(root / f"droid_like-{split}.tfrecord-00000-of-00001", "wb") as f:
            for i in range(n):
                write_record(f, droid_episode(i, 3 + i))
    return root


def test_rlds_splits_are_listed_and_one_is_read(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], caplog: pytest.LogCaptureFixture
) -> None:
    import logging

    from collage.cli import main

    root = make_split_rlds(tmp_path / "tv", {"train": 3, "val": 2}, ["train", "val", "test"])
    with caplog.at_level(logging.WARNING):
        ds = open_dataset(root)
    assert len(ds) == 3 and ds.meta["split"] == "train"  # not 5: val is not mixed in
    assert "reading split 'train'; the folder also holds val: --split NAME" in caplog.text
    assert "declares split(s) test, but no shard file holds them" in caplog.text
    assert len(open_dataset(root, split="val")) == 2
    assert main(["info", str(root)]) == 0
    out = capsys.readouterr().out
    assert (
        "splits (--split): train (1 shards, read), val (1 shards); declared but absent: test" in out
    )
    assert main(["info", str(root), "--json", "--split", "val"]) == 0
    got = json.loads(capsys.readouterr().out)
    assert got["episodes"] == 2
    assert got["splits"] == {"read": "val", "shards": {"train": 1, "val": 1}, "absent": ["test"]}
    for split, said in (
        ("test", "split 'test': declared in dataset_info.json but no shard file holds it"),
        ("nope", "split 'nope': no shard of that name (splits here: train (1 shard(s)), val"),
    ):
        assert main(["info", str(root), "--split", split]) == 2
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and said in err, err
    no_train = make_split_rlds(tmp_path / "nt", {"a": 1, "b": 1}, [])
    with pytest.raises(UserError, match=r"several splits and none is 'train' .*pick one with"):
        open_dataset(no_train)
    assert len(open_dataset(no_train, split="b")) == 1
    one = make_split_rlds(tmp_path / "one", {"val": 2}, [])  # the only split: read, no note
    assert len(open_dataset(one)) == 2


@pytest.mark.parametrize(
    ("feature", "spec", "said"),
    [
        ("state", _tensor([44, 100000, 100000, 3]), r"feature steps/observation/state declares"),
        ("wrist_image_left", _image(100000, 100000), r"declares frames of 100000x100000x3"),
        ("state", _tensor(["six"]), r"features.json: feature steps/observation/state: its shape"),
    ],
)
def test_a_huge_declared_shape_is_one_line(
    tmp_path: Path, feature: str, spec: dict, said: str
) -> None:
    root = make_rlds(tmp_path / "huge", [droid_episode(0, 3)])
    full = droid_like_spec()
    steps = full["featuresDict"]["features"]["steps"]["sequence"]["feature"]["featuresDict"]
    steps["features"]["observation"]["featuresDict"]["features"][feature] = spec
    (root / "features.json").write_text(json.dumps(full))
    with pytest.raises(UserError, match=said):
        open_dataset(root)


def test_packed_floats_of_a_broken_length_are_one_line(tmp_path: Path) -> None:
    from collage.data.tfexample import WireError, _ld

    feature = _ld(2, _ld(1, b"\x00" * 30))  # float_list, 30 bytes: 7.5 floats
    example = _ld(1, _ld(1, _ld(1, b"steps/action") + _ld(2, feature)))
    with pytest.raises(WireError, match="packed floats of 30 bytes, not 4 each"):
        parse_example(example)
    root = make_rlds(tmp_path / "bad", [example])
    with pytest.raises(UserError, match=r"record 0: not a valid tf.train.Example .* 30 bytes"):
        open_dataset(root)
