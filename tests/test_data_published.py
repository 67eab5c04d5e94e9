"""Datasets as people publish them (issue 11, items 2-9): each case is a generated file
that shows it, read through the same readers and commands users run."""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from collage.cli import main
from collage.data import episode_fingerprint, open_dataset, reader_options_for, write_robomimic
from collage.data.options import ReaderOptions
from collage.errors import UserError
from test_data_lerobot import FPS, TASKS, H, W, features, frame_value, make_v30, write_video
from test_data_rlds import _dict, _image, _tensor, droid_episode, make_rlds, png
from test_data_robomimic import make_episode

LENGTHS = [5, 7]


def make_lerobot(
    root: Path,
    *,
    ts_offset: float = 0.0,
    top_level_state: bool = False,
    missing_video: bool = False,
    rewards: bool = False,
    tasks: bool = True,
) -> Path:
    """A LeRobot v2.1 folder with the variations seen in published datasets."""
    (root / "meta").mkdir(parents=True)
    feats = features()
    if top_level_state:  # "state", not "observation.state", as some projects publish
        feats["state"] = feats.pop("observation.state")
    if missing_video:
        feats["observation.images.wrist"] = dict(feats["observation.images.top"])
    if rewards:
        feats["next.reward"] = {"dtype": "float32", "shape": [1]}
        feats["next.done"] = {"dtype": "bool", "shape": [1]}
    info = {"codebase_version": "v2.1", "fps": FPS, "chunks_size": 1000, "features": feats}
    (root / "meta" / "info.json").write_text(json.dumps(info))
    if tasks:
        (root / "meta" / "tasks.jsonl").write_text(
            "\n".join(json.dumps({"task_index": i, "task": t}) for i, t in enumerate(TASKS))
        )
    eps, start = [], 0
    for ep, n in enumerate(LENGTHS):
        t = np.arange(n)
        state_key = "state" if top_level_state else "observation.state"
        cols = {
            "action": [[float(ep), float(i), 0.5, -1.0] for i in t],
            state_key: [[ep + 0.1 * i, 1.0, 2.0, 3.0, 4.0, 5.0] for i in t],
            "timestamp": pa.array(t / FPS + ts_offset, pa.float32()),
            "frame_index": t,
            "episode_index": np.full(n, ep),
            "index": start + t,
            "task_index": np.full(n, ep % 2),
        }
        if rewards:
            cols["next.reward"] = pa.array((t == n - 1).astype(np.float32) * 2.5)
            cols["next.done"] = pa.array(t == n - 1)
        path = root / f"data/chunk-000/episode_{ep:06d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(cols), path)
        write_video(
            root / f"videos/chunk-000/observation.images.top/episode_{ep:06d}.mp4",
            [frame_value(ep, i) for i in range(n)],
        )
        entry = {"episode_index": ep, "length": n}
        if tasks:
            entry["tasks"] = [TASKS[ep % 2]]
        eps.append(json.dumps(entry))
        start += n
    (root / "meta" / "episodes.jsonl").write_text("\n".join(eps) + "\n")
    return root


def run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = main(argv)
    out, err = capsys.readouterr()
    return code, out, err


def one_line_error(err: str) -> str:
    lines = [ln for ln in err.strip().splitlines() if not ln.startswith("WARNING")]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


# --------------------------------------------------------------------- 2: LeRobot


def test_timestamps_from_one_frame_period_index_the_right_frames(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    root = make_lerobot(tmp_path / "ts", ts_offset=1 / FPS)
    with caplog.at_level(logging.WARNING):
        ds = open_dataset(root)
        for e, ep in enumerate(ds):
            rgb = ep.cameras["top"].rgb
            for i in range(len(ep)):  # the last frame too (was "truncated video?")
                assert abs(float(rgb[i].mean()) - frame_value(e, i)) < 3, (e, i)
    assert "start at 0.1000 s, not 0" in caplog.text  # said, not shifted silently


def test_v3_to_timestamp_one_frame_short_is_allowed(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    root = make_v30(tmp_path / "v3")
    meta = root / "meta/episodes/chunk-000/file-000.parquet"
    table = pq.read_table(meta).to_pylist()
    table[1]["videos/observation.images.top/to_timestamp"] -= 1 / FPS  # one frame short
    pq.write_table(pa.Table.from_pylist(table), meta)
    with caplog.at_level(logging.WARNING):
        ds = open_dataset(root)
    assert len(ds) == 3
    ep = ds[1]
    assert abs(float(ep.cameras["top"].rgb[len(ep) - 1].mean()) - frame_value(1, len(ep) - 1)) < 3
    assert "spans 6 frames at 10 fps, the data has 7 rows" in caplog.text
    assert "actions and observations" not in caplog.text


def test_listed_video_without_files(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = make_lerobot(tmp_path / "nowrist", missing_video=True)
    code, out, _ = run(["info", str(root), "--json"], capsys)
    assert code == 0
    cams = json.loads(out)["cameras"]
    assert set(cams) == {"top", "wrist"} and cams["wrist"]["missing_files"] == 2
    assert "missing_files" not in cams["top"]
    code, out, _ = run(["info", str(root)], capsys)
    assert "wrist: rgb" in out and "MISSING" in out
    ds = open_dataset(root)
    # Only using it fails, with one line naming the file; the rest reads.
    assert ds[0].cameras["top"].rgb[0].shape == (H, W, 3)
    with pytest.raises(UserError, match=r"video file missing .*camera wrist"):
        ds[0].cameras["wrist"].rgb[0]
    assert ds.fingerprint_of(["instruction"]) and ds.fingerprint_of(["rgb"], ["top"])
    assert ds.fingerprint  # every stream: a missing file is a state, not an error


def test_state_without_observation_prefix(tmp_path: Path) -> None:
    root = make_lerobot(tmp_path / "top", top_level_state=True)
    for opts in (ReaderOptions(), ReaderOptions(state_keys=("state",))):
        ep = open_dataset(root, opts)[1]
        np.testing.assert_allclose(ep.ee_pos[:, 0], 1 + 0.1 * np.arange(7), rtol=1e-6)
        assert ep.low_dim["state"].shape == (7, 6)
    assert open_dataset(root).meta["ee_pos"] == {"keys": ["state"], "from_state": True}


# ------------------------------------------------------------- 3: reader options


def test_every_dataset_command_takes_the_same_reader_flags() -> None:
    from collage.cli import cli

    wanted = {
        "--camera",
        "--image-orientation",
        "--ee-pos-key",
        "--state-key",
        "--action-key",
        "--instruction-key",
        "--split",
        "--episodes",
        "--tasks",
        "--exclude-tasks",
        "--skip-missing",
        "--no-cameras",
        "--data-path-template",
        "--video-path-template",
    }
    for name in ("info", "convert", "segment", "embed", "retrieve", "weigh", "train"):
        opts = {o for p in cli.commands[name].params for o in getattr(p, "opts", [])}
        assert wanted <= opts, (name, wanted - opts)
    for name in ("embed", "retrieve"):  # cameras to embed: another name, another meaning
        opts = {o for p in cli.commands[name].params for o in getattr(p, "opts", [])}
        assert "--embed-camera" in opts


def test_reader_flags_reach_the_reader(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "renamed.hdf5"
    with h5py.File(path, "w") as f:
        g = f.create_group("data/demo_0")
        g.create_dataset("act", data=np.ones((30, 2)))
        g.create_dataset("obs/tcp", data=np.cumsum(np.full((30, 3), 0.01), axis=0))
    code, _, err = run(["info", str(path)], capsys)
    assert code == 2 and "missing required key 'actions'" in one_line_error(err)
    code, out, _ = run(
        ["info", str(path), "--action-key", "act", "--ee-pos-key", "tcp", "--json"], capsys
    )
    assert code == 0 and json.loads(out)["ee_pos"] == {"keys": ["obs/tcp"], "from_state": False}
    code, out, _ = run(["segment", str(path), "--action-key", "act", "--ee-pos-key", "tcp"], capsys)
    assert code == 0 and "demo_0: 0-30" in out
    dst = tmp_path / "conv.hdf5"
    assert (
        run(
            [
                "convert",
                str(path),
                str(dst),
                "--to",
                "robomimic",
                "--action-key",
                "act",
                "--ee-pos-key",
                "tcp",
            ],
            capsys,
        )[0]
        == 0
    )
    np.testing.assert_array_equal(open_dataset(dst)[0].actions, np.ones((30, 2)))


def test_a_wrong_camera_lists_the_cameras_that_exist(tmp_path: Path) -> None:
    h5 = write_robomimic(tmp_path / "a.hdf5", [make_episode(0)])
    lerobot = make_lerobot(tmp_path / "le")
    rlds = make_rlds(tmp_path / "rlds", [droid_episode(0, 3)])
    for path, have in (
        (h5, "agentview"),
        (lerobot, "top"),
        (rlds, "exterior_image_1_left, wrist_image_left"),
    ):
        with pytest.raises(UserError, match=f"camera\\(s\\) wrist2 not found \\(cameras: {have}"):
            open_dataset(path, cameras=("wrist2",))


def test_a_wrong_ee_pos_key_fails_instead_of_falling_back(tmp_path: Path) -> None:
    rlds = make_rlds(tmp_path / "rlds", [droid_episode(0, 3)])
    lerobot = make_lerobot(tmp_path / "le")
    h5 = write_robomimic(tmp_path / "a.hdf5", [make_episode(0)])
    for path in (rlds, lerobot, h5):
        assert open_dataset(path).meta["ee_pos"]["keys"]  # the defaults read it
        with pytest.raises(UserError, match=r"missing required key.*eef_xyz"):
            open_dataset(path, ee_pos_keys=("eef_xyz",))


def test_config_data_table_gives_the_same_reader_options() -> None:
    from collage.experiment.config import FilesDataConfig

    files = FilesDataConfig(
        prior=("p",),
        targets=("t",),
        cameras=("top",),
        image_orientation="rotate-180",
        ee_pos_keys=("tcp",),
        state_keys=("joints",),
        action_keys=("act",),
        instruction_keys=("lang",),
        split="train",
    )
    assert reader_options_for(files) == ReaderOptions(
        cameras=("top",),
        image_orientation="rotate-180",
        ee_pos_keys=("tcp",),
        state_keys=("joints",),
        action_keys=("act",),
        instruction_keys=("lang",),
        split="train",
    )
    assert reader_options_for(FilesDataConfig()) == ReaderOptions()
    # As open_dataset keywords: only what differs from the defaults.
    assert reader_options_for(FilesDataConfig()).overrides() == {}
    assert reader_options_for(files).overrides()["ee_pos_keys"] == ["tcp"]
    assert ReaderOptions(**reader_options_for(files).overrides()) == reader_options_for(files)


# -------------------------------------------------------- 4: joint-space robots


def test_joint_space_robot_is_said_in_info_and_warned_in_segment(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], caplog: pytest.LogCaptureFixture
) -> None:
    root = make_lerobot(tmp_path / "joints")  # only observation.state: no end-effector key
    code, out, _ = run(["info", str(root)], capsys)
    assert code == 0 and "ee_pos: first 3 entries of observation.state" in out
    assert "joint angles" in out
    code, out, _ = run(["info", str(root), "--json"], capsys)
    assert json.loads(out)["ee_pos"] == {"keys": ["observation.state"], "from_state": True}
    with caplog.at_level(logging.WARNING):
        code, out, _ = run(["segment", str(root)], capsys)
    assert code == 0 and "no end-effector position key" in caplog.text
    assert "--ee-pos-key" in caplog.text


# ----------------------------------------------------------------- 5: language


def test_no_instructions_warns_once(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    root = make_lerobot(tmp_path / "silent", tasks=False)
    path = tmp_path / "no_language_demo.hdf5"
    with h5py.File(path, "w") as f:
        for i in range(3):
            g = f.create_group(f"data/demo_{i}")
            g.create_dataset("actions", data=np.zeros((3, 2)))
            g.create_dataset("obs/eef_pos", data=np.zeros((3, 3)))
    with caplog.at_level(logging.WARNING):
        for _ in range(2):
            assert open_dataset(root)[0].instruction == ""
            assert open_dataset(path)[0].instruction == "no language"
    assert caplog.text.count("no language instructions") == 2  # once per dataset


def test_an_empty_instruction_round_trips_through_convert_as_empty(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    src = write_robomimic(
        tmp_path / "pick_cube.hdf5",
        [make_episode(0, instruction=""), make_episode(1, instruction="")],
    )
    assert [e.instruction for e in open_dataset(src)] == ["", ""]
    dst = tmp_path / "again.hdf5"
    assert run(["convert", str(src), str(dst), "--to", "robomimic"], capsys)[0] == 0
    assert [e.instruction for e in open_dataset(dst)] == ["", ""]
    mixed = write_robomimic(
        tmp_path / "mixed.hdf5",
        [make_episode(0, instruction=""), make_episode(1, instruction="lift")],
    )
    assert [e.instruction for e in open_dataset(mixed)] == ["", "lift"]


# ------------------------------------------------------ 6: robomimic trainability


def _robomimic_sequence_dataset_reads(path: Path, dataset_keys: tuple[str, ...]) -> dict:
    """What robomimic's SequenceDataset (robomimic/utils/dataset.py) reads, with its
    default dataset_keys ("actions", "rewards", "dones") and hdf5_load_next_obs=False (BC's
    setting): demos sorted by int(name[5:]), attrs num_samples, obs/<key>, and
    data/<demo>/<key> for each dataset key as float32 (KeyError if absent)."""
    out = {}
    with h5py.File(path, "r") as f:
        demos = sorted(f["data"].keys(), key=lambda d: int(d[5:]))
        for ep in demos:
            n = int(f[f"data/{ep}"].attrs["num_samples"])
            item = {k: f[f"data/{ep}/{k}"][()].astype("float32") for k in dataset_keys}
            item["obs"] = {k: f[f"data/{ep}/obs/{k}"][()] for k in f[f"data/{ep}/obs"]}
            assert item["actions"].shape[0] == n
            assert item["rewards"].shape == (n,) and item["dones"].shape == (n,)
            out[ep] = item
        assert int(f["data"].attrs["total"]) == sum(v["actions"].shape[0] for v in out.values())
        json.loads(f["data"].attrs["env_args"])
    return out


def test_written_files_have_what_robomimic_reads(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    keys = ("actions", "rewards", "dones")
    plain = write_robomimic(tmp_path / "plain.hdf5", [make_episode(i, t=4 + i) for i in range(3)])
    read = _robomimic_sequence_dataset_reads(plain, keys)
    assert list(read) == ["demo_0", "demo_1", "demo_2"]
    for ep in read.values():  # no rewards in the source: zeros and a final done
        n = len(ep["dones"])
        assert not ep["rewards"].any() and ep["dones"].tolist() == [0] * (n - 1) + [1]
    # The source's rewards and dones where it has them (LeRobot next.reward / next.done).
    root = make_lerobot(tmp_path / "rew", rewards=True)
    dst = tmp_path / "rew.hdf5"
    assert run(["convert", str(root), str(dst), "--to", "robomimic"], capsys)[0] == 0
    read = _robomimic_sequence_dataset_reads(dst, keys)
    assert read["demo_1"]["rewards"].tolist() == [0.0] * 6 + [2.5]
    assert read["demo_1"]["dones"].tolist() == [0.0] * 6 + [1.0]
    with h5py.File(dst) as f:
        assert f["data/demo_0/dones"].dtype == np.int64  # as robomimic's own files
    # Materialised retrieved sets too.
    from collage.retrieval.matches import Match
    from collage.retrieval.materialize import write_retrieved_set

    prior = open_dataset(dst)
    m = Match(
        modality="visual",
        target_episode=0,
        seg_start=0,
        seg_end=2,
        prior_dataset=str(dst),
        episode_index=1,
        episode_key=prior[1].key,
        start=4,
        end=7,
        cost=0.0,
        rank=0,
    )
    rset = write_retrieved_set(tmp_path / "set.hdf5", [m], prior, frame_stack=1, action_chunk=1)
    read = _robomimic_sequence_dataset_reads(rset, keys)
    assert read["demo_0"]["rewards"].tolist() == [0.0, 0.0, 0.0, 2.5, 2.5]


# --------------------------------------------------------------- 7: mixed folders


def test_a_folder_with_hdf5_and_rlds_shards_is_refused_naming_both(tmp_path: Path) -> None:
    root = make_rlds(tmp_path / "mixed", [droid_episode(0, 3)])
    write_robomimic(root / "extra.hdf5", [make_episode(0)])
    with pytest.raises(UserError, match=r"HDF5 files \(extra.hdf5\)") as err:
        open_dataset(root)
    assert "RLDS shards (droid_like-train.tfrecord-00000-of-00001)" in str(err.value)
    (root / "features.json").unlink()  # shards nothing can read still count
    with pytest.raises(UserError, match="more than one kind"):
        open_dataset(root)


# ------------------------------------------------------------------ 8: provenance


def test_provenance_is_absolute_and_carries_the_fingerprint(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    src = write_robomimic(tmp_path / "my_ds.hdf5", [make_episode(0)])
    with h5py.File(src, "a") as f:  # a raw source: no provenance of its own
        for k in ("source", "episode_key", "source_fingerprint"):
            del f["data/demo_0"].attrs[k]
    monkeypatch.chdir(tmp_path)
    assert run(["convert", "my_ds.hdf5", "out.hdf5", "--to", "robomimic"], capsys)[0] == 0
    prov = open_dataset("out.hdf5")[0].provenance
    assert prov.source == os.path.join(str(tmp_path), "my_ds.hdf5")
    assert prov.fingerprint == episode_fingerprint(open_dataset("my_ds.hdf5")[0])


# ------------------------------------------------------------------ 9: NaN / inf


def _nan_file(path: Path, key: str, where: tuple[int, ...]) -> Path:
    write_robomimic(path, [make_episode(0, t=8), make_episode(1, t=8)])
    with h5py.File(path, "a") as f:
        arr = f[f"data/demo_1/{key}"][()]
        arr[where] = np.nan
        del f[f"data/demo_1/{key}"]
        f["data/demo_1"].create_dataset(key, data=arr)
    return path


@pytest.mark.parametrize(
    ("key", "where", "shown"),
    [
        ("actions", (3, 2), "actions is nan at index [3, 2]"),
        ("obs/ee_pos", (5, 0), "obs/ee_pos is nan at index [5, 0]"),
        ("obs/joint_pos", (0, 6), "obs/joint_pos is nan at index [0, 6]"),
        ("obs/agentview_depth", (6, 1, 2), "obs/agentview_depth is nan at index [6, 1, 2]"),
    ],
)
def test_non_finite_numbers_stop_with_file_episode_key_and_index(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], key: str, where: tuple[int, ...], shown: str
) -> None:
    path = _nan_file(tmp_path / "nan.hdf5", key, where)
    code, _, err = run(
        ["convert", str(path), str(tmp_path / "out.hdf5"), "--to", "robomimic"], capsys
    )
    line = one_line_error(err)
    assert code == 2 and str(path) in line and "episode ep1" in line and shown in line
    assert not (tmp_path / "out.hdf5").exists()


@pytest.mark.parametrize("key", ["actions", "obs/joint_pos"])
def test_a_float64_value_beyond_float32_is_named_with_the_range(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], key: str
) -> None:
    import warnings

    path = tmp_path / "big.hdf5"
    write_robomimic(path, [make_episode(0, t=8), make_episode(1, t=8)])
    with h5py.File(path, "a") as f:
        arr = f[f"data/demo_1/{key}"][()].astype(np.float64)
        arr[4, 1] = -1e39  # finite in float64, -inf in float32
        del f[f"data/demo_1/{key}"]
        f["data/demo_1"].create_dataset(key, data=arr)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no numpy "overflow encountered in cast"
        code, _, err = run(
            ["convert", str(path), str(tmp_path / "out.hdf5"), "--to", "robomimic"], capsys
        )
    line = one_line_error(err)
    assert code == 2 and "episode ep1" in line and "RuntimeWarning" not in err
    assert f"{key} is -1e+39 at index [4, 1], outside float32's range (±3.402823e+38)" in line
    assert not (tmp_path / "out.hdf5").exists()


def test_nan_actions_stop_state_embedding(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = _nan_file(tmp_path / "nan.hdf5", "actions", (2, 0))
    code, _, err = run(
        [
            "embed",
            str(path),
            "--modality",
            "br",
            "--cache",
            str(tmp_path / "cache"),
            "--epochs",
            "1",
            "--quiet",
        ],
        capsys,
    )
    assert code == 2 and "actions is nan at index [2, 0]" in one_line_error(err)
    assert not any((tmp_path / "cache").glob("br-vae-*/vectors.npy"))


def test_inf_in_an_rlds_state(tmp_path: Path) -> None:
    from collage.data.tfexample import encode_example

    t = 3
    spec = _dict(
        {
            "steps": {
                "pythonClassName": "tensorflow_datasets.core.features.dataset_feature.Dataset",
                "sequence": {
                    "feature": _dict(
                        {
                            "action": _tensor([2]),
                            "observation": _dict({"state": _tensor([3]), "image": _image(8, 12)}),
                        }
                    ),
                    "length": "-1",
                },
            }
        }
    )
    state = np.zeros(t * 3, np.float32)
    state[4] = np.inf
    rec = encode_example(
        {
            "steps/action": np.zeros(t * 2, np.float32),
            "steps/observation/state": state,
            "steps/observation/image": [png(np.zeros((8, 12, 3), np.uint8))] * t,
        }
    )
    root = make_rlds(tmp_path / "inf", [rec])
    (root / "features.json").write_text(json.dumps(spec))
    with pytest.raises(
        UserError,
        match=r"episode .*/0: steps/observation/state is inf at "
        r"index \[1, 1\]",
    ):
        open_dataset(root)[0]
