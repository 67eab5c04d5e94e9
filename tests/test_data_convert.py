"""Convert what is there (issue 20, item 4): episode and task selection, absent files found
before any decoding, low-dim-only reads, what `info` says, what conversion keeps. Each case
is a generated file that shows it."""

from __future__ import annotations

import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from collage.data import open_dataset, write_robomimic
from collage.data.options import ReaderOptions, format_ranges, parse_ranges
from collage.errors import UserError
from test_data_lerobot import FPS, TASKS
from test_data_published import make_lerobot, one_line_error, run
from test_data_rlds import droid_episode, make_rlds
from test_data_robomimic import make_episode


def test_episode_ranges_parse_and_print() -> None:
    assert parse_ranges("0-2,5, 7-8") == (0, 1, 2, 5, 7, 8)
    assert parse_ranges("3,1,3") == (3, 1)
    assert format_ranges([0, 1, 2, 5, 7, 8]) == "0-2, 5, 7-8"
    for bad in ("a", "3-1", "-2", "1,,2", "0-99999999999"):
        with pytest.raises(UserError, match="--episodes"):
            parse_ranges(bad)
    assert ReaderOptions.from_settings(episodes="0-1").episodes == (0, 1)
    assert ReaderOptions.from_settings(no_cameras=True).cameras == ()
    with pytest.raises(UserError, match="exclude each other"):
        ReaderOptions.from_settings(no_cameras=True, cameras=("top",))


def test_episodes_and_tasks_select_in_every_reader(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    h5 = write_robomimic(
        tmp_path / "a.hdf5", [make_episode(i, instruction=f"task {i % 2}") for i in range(5)]
    )
    lerobot = make_lerobot(tmp_path / "le")  # episodes 0 and 1, TASKS[0] and TASKS[1]
    rlds = make_rlds(tmp_path / "rlds", [droid_episode(i, 3) for i in range(4)])
    assert [e.key for e in open_dataset(h5, episodes=(0, 2, 3))] == ["ep0", "ep2", "ep3"]
    assert [e.key for e in open_dataset(h5, tasks=("task 1",))] == ["ep1", "ep3"]
    assert [e.key for e in open_dataset(h5, episodes=(0, 1, 2), tasks=("task 0",))] == [
        "ep0",
        "ep2",
    ]
    assert [e.key for e in open_dataset(lerobot, episodes=(1,))] == ["episode_000001"]
    assert [e.instruction for e in open_dataset(lerobot, tasks=(TASKS[0],))] == [TASKS[0]]
    ds = open_dataset(rlds, episodes=(1, 3))
    assert len(ds) == 2 and ds[0].key.endswith("/1") and ds[1].key.endswith("/3")
    # A number or task the data lacks: one line naming what exists.
    with pytest.raises(UserError, match=r"episode\(s\) 5, 9 not in the data \(it has 0-4\)"):
        open_dataset(h5, episodes=(1, 5, 9))
    with pytest.raises(UserError, match=r"task\(s\) 'fly' not in the data \(it has 2: "):
        open_dataset(lerobot, tasks=("fly",))
    dst = tmp_path / "sel.hdf5"
    code, out, _ = run(
        [
            "convert",
            str(h5),
            str(dst),
            "--to",
            "robomimic",
            "--episodes",
            "1-3",
            "--tasks",
            "task 1",
        ],
        capsys,
    )
    assert code == 0 and "wrote 2 episodes" in out
    assert [e.key for e in open_dataset(dst)] == ["ep1", "ep3"]
    code, _, err = run(["info", str(h5), "--episodes", "x-1"], capsys)
    assert code == 2 and "is not an index or a range" in one_line_error(err)


def test_exclude_tasks_and_camera_map_in_every_reader(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """What a config entry selects and renames, every reader does (and convert, for
    --exclude-tasks)."""
    h5 = write_robomimic(
        tmp_path / "a.hdf5", [make_episode(i, instruction=f"task {i % 2}") for i in range(5)]
    )
    lerobot = make_lerobot(tmp_path / "le")
    rlds = make_rlds(tmp_path / "rlds", [droid_episode(i, 3) for i in range(4)])
    assert [e.key for e in open_dataset(h5, exclude_tasks=("task 1",))] == ["ep0", "ep2", "ep4"]
    assert [e.instruction for e in open_dataset(lerobot, exclude_tasks=(TASKS[0],))] == [TASKS[1]]
    with pytest.raises(UserError, match=r"task\(s\) 'fly' not in the data"):
        open_dataset(h5, exclude_tasks=("fly",))
    for path in (h5, lerobot, rlds):
        name = sorted(open_dataset(path)[0].cameras)[0]
        ds = open_dataset(path, camera_map=(("run_cam", name),))
        assert "run_cam" in ds[0].cameras and name not in ds[0].cameras, path
        with pytest.raises(UserError, match=r"camera_map: run_cam = 'nope': the data has no "):
            open_dataset(path, camera_map=(("run_cam", "nope"),))
    dst = tmp_path / "rest.hdf5"
    code, out, _ = run(
        ["convert", str(h5), str(dst), "--to", "robomimic", "--exclude-tasks", "task 1"], capsys
    )
    assert code == 0 and "wrote 3 episodes" in out


def test_tasks_known_only_from_the_data_rows_select_too(tmp_path: Path) -> None:
    root = make_lerobot(tmp_path / "le")
    lines = (root / "meta/episodes.jsonl").read_text().splitlines()
    (root / "meta/episodes.jsonl").write_text(
        "\n".join(
            json.dumps({k: v for k, v in json.loads(ln).items() if k != "tasks"}) for ln in lines
        )
    )
    ds = open_dataset(root, tasks=(TASKS[1],))  # episode 1's task_index is 1
    assert [e.key for e in ds] == ["episode_000001"] and ds[0].instruction == TASKS[1]
    assert ds.meta["instruction_source"] == ["task_index in the data rows (meta/tasks)"]


def _lerobot_with_absent_video(root: Path) -> tuple[Path, Path]:
    root = make_lerobot(root)
    gone = root / "videos/chunk-000/observation.images.top/episode_000001.mp4"
    gone.unlink()
    return root, gone


def test_absent_files_stop_convert_before_any_decoding(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    root, _ = _lerobot_with_absent_video(tmp_path / "le")

    def no_decoding(*args: object, **kwargs: object) -> None:
        raise AssertionError("decoded a frame before finding the absent file")

    monkeypatch.setattr("collage.data.lerobot_reader.decode_frames", no_decoding)
    dst = tmp_path / "out.hdf5"
    code, _, err = run(["convert", str(root), str(dst), "--to", "robomimic"], capsys)
    line = one_line_error(err)
    assert code == 2 and not dst.exists()
    assert "1 file(s) absent for 1 episode(s): " in line
    assert "videos/chunk-000/observation.images.top/episode_000001.mp4" in line
    assert "looked for data at data/chunk-" in line and "video at videos/chunk-" in line
    assert "--skip-missing" in line
    # Low-dimensional data alone converts every episode, without decoding anything.
    code, out, _ = run(
        ["convert", str(root), str(dst), "--to", "robomimic", "--no-cameras"], capsys
    )
    assert code == 0 and "wrote 2 episodes" in out
    back = open_dataset(dst)
    assert [len(e) for e in back] == [5, 7] and all(not e.cameras for e in back)


def test_skip_missing_leaves_out_and_lists_the_episodes(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], caplog: pytest.LogCaptureFixture
) -> None:
    root, _ = _lerobot_with_absent_video(tmp_path / "le")
    dst = tmp_path / "out.hdf5"
    with caplog.at_level(logging.WARNING):
        code, out, _ = run(
            ["convert", str(root), str(dst), "--to", "robomimic", "--skip-missing"], capsys
        )
    assert code == 0 and "left out 1 episodes whose files are absent" in out
    assert "episode_000001" in out and "wrote 1 episodes" in out
    code, out, _ = run(["info", str(root), "--json", "--skip-missing"], capsys)
    j = json.loads(out)
    assert j["skipped"] == ["episode_000001"] and j["missing_files"] == [] and j["episodes"] == 1
    assert "episode_000001" in j["notes"]["skipped"]
    (ep,) = open_dataset(dst)
    assert ep.cameras["top"].rgb.shape == (5, 16, 24, 3)
    assert ep.provenance is not None and ep.provenance.episode_key == "episode_000000"
    # An absent data file is found the same way.
    (root / "data/chunk-000/episode_000000.parquet").unlink()
    with pytest.raises(UserError, match="leaves no episode"):
        open_dataset(root, skip_missing=True)


def test_info_names_absent_files_and_the_template_it_used(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root = make_lerobot(tmp_path / "le")
    info = json.loads((root / "meta/info.json").read_text())
    info["video_path"] = (
        "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
    )
    (root / "meta/info.json").write_text(json.dumps(info))
    shutil.move(root / "videos", root / "video")  # the folder is not what info.json says
    code, out, _ = run(["info", str(root)], capsys)
    assert code == 0
    line = next(ln for ln in out.splitlines() if ln.startswith("MISSING"))
    assert "2 file(s) absent for 2 episode(s)" in line
    assert "videos/chunk-000/observation.images.top/episode_000000.mp4" in line
    assert "video at videos/chunk-{episode_chunk:03d}/{video_key}/" in line
    assert "no folder videos/ under" in line and "it has data, meta, video" in line
    code, out, _ = run(["info", str(root), "--json"], capsys)
    j = json.loads(out)
    assert j["missing_files"] == [
        str(root / f"videos/chunk-000/observation.images.top/episode_00000{i}.mp4")
        for i in range(2)
    ]
    assert "2 file(s) absent" in j["notes"]["missing"] and j["skipped"] == []
    # Many absent files: a few named, a count for the rest.
    many = make_lerobot(tmp_path / "many", missing_video=True)  # wrist: none of its files
    shutil.rmtree(many / "videos")
    code, out, _ = run(["info", str(many), "--json"], capsys)
    j = json.loads(out)
    assert len(j["missing_files"]) == 4 and all(f.endswith(".mp4") for f in j["missing_files"])
    assert "4 file(s) absent for 2 episode(s)" in j["notes"]["missing"]
    assert "and 1 more" in j["notes"]["missing"]


def test_info_shows_fps_extras_and_instruction_source(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root = make_lerobot(tmp_path / "le", rewards=True)
    code, out, _ = run(["info", str(root), "--json"], capsys)
    j = json.loads(out)
    assert j["fps"] == FPS and j["fps_source"] == "meta/info.json"
    assert j["extras"] == {"dones": 2, "rewards": 2}
    assert j["instruction_source"] == ["tasks in the episode metadata"]
    code, out, _ = run(["info", str(root)], capsys)
    assert "fps: 10 (meta/info.json)" in out
    assert "also: dones (2 episodes), rewards (2 episodes)" in out
    path = tmp_path / "sim.hdf5"
    with h5py.File(path, "w") as f:
        f.create_group("data").attrs["env_args"] = json.dumps(
            {"env_name": "Lift", "type": 1, "env_kwargs": {"control_freq": 20}}
        )
        for i in range(2):
            g = f.create_group(f"data/demo_{i}")
            g.create_dataset("actions", data=np.zeros((4, 7)))
            g.create_dataset("states", data=np.zeros((4, 9)))
            g.create_dataset("obs/eef_pos", data=np.zeros((4, 3)))
    code, out, _ = run(["info", str(path), "--json"], capsys)
    j = json.loads(out)
    assert j["fps"] == 20 and j["fps_source"] == "env_args control_freq"
    assert j["extras"] == {"states": 2} and j["instruction_source"] == ["env_args"]
    rlds = make_rlds(tmp_path / "rlds", [droid_episode(0, 3)])
    code, out, _ = run(["info", str(rlds)], capsys)
    assert code == 0
    assert "fps: not recorded" in out and "instructions from: features " in out


def test_robomimic_without_instructions_uses_env_args_before_the_file_name(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    for env, expected in (("Lift", "Lift"), ("unknown", "test"), (None, "test")):
        path = tmp_path / str(env) / "test.hdf5"
        path.parent.mkdir()
        with h5py.File(path, "w") as f:
            if env is not None:
                f.create_group("data").attrs["env_args"] = json.dumps({"env_name": env})
            g = f.create_group("data/demo_0")
            g.create_dataset("actions", data=np.zeros((3, 2)))
            g.create_dataset("obs/eef_pos", data=np.zeros((3, 3)))
        with caplog.at_level(logging.WARNING):
            ds = open_dataset(path)
        assert ds[0].instruction == expected, env
        assert ds.meta["instruction_source"] == (["env_args"] if env == "Lift" else ["file name"])
    assert "using the environment name in env_args" in caplog.text


def _robomimic_filter_key(path: Path, key: str) -> list[str]:
    """robomimic's FileUtils.get_demos_for_filter_key: decoded mask/<key> entries."""
    with h5py.File(path, "r") as f:
        return [elem.decode("utf-8") for elem in np.array(f[f"mask/{key}"][:])]


def test_masks_survive_convert_and_split_reads_them(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    src = write_robomimic(
        tmp_path / "src.hdf5",
        [make_episode(i) for i in range(5)],
        masks={"train": [0, 1, 3], "valid": [2, 4]},
    )
    assert [e.key for e in open_dataset(src, split="valid")] == ["ep2", "ep4"]
    with pytest.raises(UserError, match=r"no filter key 'test' .*it has: train, valid"):
        open_dataset(src, split="test")
    dst = tmp_path / "dst.hdf5"
    assert run(["convert", str(src), str(dst), "--to", "robomimic"], capsys)[0] == 0
    assert _robomimic_filter_key(dst, "train") == ["demo_0", "demo_1", "demo_3"]
    assert _robomimic_filter_key(dst, "valid") == ["demo_2", "demo_4"]
    code, out, _ = run(["info", str(dst)], capsys)
    assert code == 0
    assert "filter keys (mask/, --split): train (3 demos), valid (2 demos)" in out
    # A selection renumbers the demos; the masks follow them (empty ones are left out).
    sub = tmp_path / "sub.hdf5"
    assert (
        run(["convert", str(src), str(sub), "--to", "robomimic", "--episodes", "1-3"], capsys)[0]
        == 0
    )
    assert _robomimic_filter_key(sub, "train") == ["demo_0", "demo_2"]
    assert _robomimic_filter_key(sub, "valid") == ["demo_1"]
    val = tmp_path / "val.hdf5"
    assert (
        run(["convert", str(src), str(val), "--to", "robomimic", "--split", "valid"], capsys)[0]
        == 0
    )
    with h5py.File(val) as f:
        assert sorted(f["mask"]) == ["valid"]
    with pytest.raises(UserError, match="no filter key 'train'"):
        open_dataset(val, split="train")


def test_convert_keeps_that_ee_pos_is_a_joint_state(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], caplog: pytest.LogCaptureFixture
) -> None:
    root = make_lerobot(tmp_path / "joints")  # only observation.state
    dst = tmp_path / "joints.hdf5"
    assert run(["convert", str(root), str(dst), "--to", "robomimic"], capsys)[0] == 0
    back = open_dataset(dst)
    assert back.meta["ee_pos"] == {"keys": ["observation.state"], "from_state": True}
    code, out, _ = run(["info", str(dst), "--json"], capsys)
    assert code == 0
    assert json.loads(out)["ee_pos"] == {"keys": ["observation.state"], "from_state": True}
    with caplog.at_level(logging.WARNING):
        assert run(["segment", str(dst)], capsys)[0] == 0
    assert "no end-effector position key" in caplog.text
    # A real end-effector key stays one.
    plain = write_robomimic(tmp_path / "plain.hdf5", [make_episode(0)])
    again = tmp_path / "again.hdf5"
    assert run(["convert", str(plain), str(again), "--to", "robomimic"], capsys)[0] == 0
    assert open_dataset(again).meta["ee_pos"] == {"keys": ["obs/ee_pos"], "from_state": False}


# ------------------------------------------------ honest conversion: what the data holds


def _raw_demo_file(path: Path, frames: np.ndarray, *, t: int = 4) -> Path:
    """A robomimic file of one demo whose `agentview_image` is `frames` as stored."""
    with h5py.File(path, "w") as f:
        g = f.create_group("data/demo_0")
        g.create_dataset("actions", data=np.zeros((t, 2)))
        g.create_dataset("obs/eef_pos", data=np.zeros((t, 3)))
        g.create_dataset("obs/agentview_image", data=frames)
    return path


def test_float_frames_in_0_1_are_scaled_once_and_other_dtypes_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], caplog: pytest.LogCaptureFixture
) -> None:
    rng = np.random.default_rng(0)
    pixels = rng.integers(0, 256, (4, 5, 6, 3)).astype(np.uint8)
    src = _raw_demo_file(tmp_path / "float.hdf5", (pixels / 255.0).astype(np.float32))
    dst = tmp_path / "float-out.hdf5"
    with caplog.at_level(logging.WARNING):
        assert run(["convert", str(src), str(dst), "--to", "robomimic"], capsys)[0] == 0
        # The embedding path reads the same frames: uint8, not black, no second warning.
        read = np.asarray(open_dataset(src)[0].cameras["agentview"].rgb[1:3])
    warnings = [r.getMessage() for r in caplog.records if "scaled ×255" in r.getMessage()]
    assert len(warnings) == 1 and "'agentview'" in warnings[0], warnings
    np.testing.assert_array_equal(read, pixels[1:3])
    with h5py.File(dst) as f:
        assert f["data/demo_0/obs/agentview_image"].dtype == np.uint8
        np.testing.assert_array_equal(f["data/demo_0/obs/agentview_image"][()], pixels)
    for name, frames, said in (
        ("int16", pixels.astype(np.int16) + 256, "int16"),
        ("wide", (pixels / 255.0 * 2).astype(np.float32), "float32 with values in [0"),
    ):
        src = _raw_demo_file(tmp_path / f"{name}.hdf5", frames)
        out = tmp_path / f"{name}-out.hdf5"
        code, _, err = run(["convert", str(src), str(out), "--to", "robomimic"], capsys)
        line = one_line_error(err)
        assert code == 2 and "agentview" in line, line
        assert f"RGB frames are {said}" in line, line
        assert not out.exists()
    # An in-memory episode's frames pass the same rule in the writer.
    ep = make_episode(0, t=4)
    ep.cameras["agentview"].rgb = (pixels[:, :8, :10] / 255.0).astype(np.float64)
    ep.cameras["agentview"].depth = ep.cameras["agentview"].segmentation = None
    back = open_dataset(write_robomimic(tmp_path / "mem.hdf5", [ep]))[0]
    np.testing.assert_array_equal(np.asarray(back.cameras["agentview"].rgb), pixels[:, :8, :10])
    ep.cameras["agentview"].rgb = pixels.astype(np.int32)
    with pytest.raises(UserError, match="RGB frames are int32"):
        write_robomimic(tmp_path / "mem32.hdf5", [ep])


def test_a_fifo_or_device_is_not_a_dataset(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    fifo = tmp_path / "pipe.hdf5"
    os.mkfifo(fifo)
    for path, kind in ((fifo, "a FIFO"), (Path("/dev/zero"), "a character device")):
        for argv in (["info", str(path)], ["convert", str(path), str(tmp_path / "o.hdf5")]):
            code, _, err = run(
                [*argv, *(["--to", "robomimic"] if argv[0] == "convert" else [])], capsys
            )
            assert code == 2, err
            assert one_line_error(err).endswith(
                f"{path}: not a dataset ({kind}, not a regular file or a folder)"
            )
    assert not (tmp_path / "o.hdf5").exists()


def test_the_search_for_hdf5_files_below_a_folder_is_bounded(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from collage.data import hdf5_reader

    deep = tmp_path / "deep" / "a" / "b" / "c"
    deep.mkdir(parents=True)
    write_robomimic(deep / "x.hdf5", [make_episode(0)])
    assert run(["info", str(tmp_path / "deep")], capsys)[0] == 0  # within the bounds
    monkeypatch.setattr(hdf5_reader, "SEARCH_DEPTH", 2)
    code, _, err = run(["info", str(tmp_path / "deep")], capsys)
    assert code == 2 and "stopped at folders more than 2 levels deep" in one_line_error(err)
    monkeypatch.setattr(hdf5_reader, "SEARCH_DEPTH", 6)
    wide = tmp_path / "wide"
    for i in range(30):
        (wide / f"d{i}").mkdir(parents=True)
    monkeypatch.setattr(hdf5_reader, "SEARCH_ENTRIES", 20)
    code, _, err = run(["info", str(wide)], capsys)
    assert code == 2 and "stopped at more than 20 files and folders" in one_line_error(err)


@pytest.fixture(scope="module")
def big_source(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Random pixels (gzip cannot shrink them): converting takes seconds, not milliseconds."""
    path, episodes, t = tmp_path_factory.mktemp("big") / "big.hdf5", 20, 64
    rng = np.random.default_rng(0)
    eps = []
    for i in range(episodes):
        ep = make_episode(i, t=t, rich=False)
        ep.cameras["agentview"].rgb = rng.integers(0, 256, (t, 96, 96, 3), dtype=np.uint8)
        eps.append(ep)
    return write_robomimic(path, eps)


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_during_convert_exits_130_and_leaves_nothing(
    tmp_path: Path, signum: int, big_source: Path
) -> None:
    src = big_source
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    dst = out_dir / "big.hdf5"
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1] / "src")}
    argv = [sys.executable, "-m", "collage.cli", "convert", str(src), str(dst), "--to", "robomimic"]
    proc = subprocess.Popen(argv, env=env, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    # Signal once the writer has written into its temporary (mid-file, inside h5py).
    while time.monotonic() < deadline and proc.poll() is None:
        partial = [p for p in out_dir.iterdir() if p.name.endswith(".partial")]
        if partial and partial[0].exists() and partial[0].stat().st_size > 1_000_000:
            break
        time.sleep(0.01)
    assert proc.poll() is None, "convert finished before it could be interrupted"
    proc.send_signal(signum)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, (proc.returncode, err)
    # click reports Ctrl-C as an abort; both are the CLI's one line for KeyboardInterrupt
    assert err.strip().splitlines()[-1] in ("collage: aborted", "collage: interrupted"), err
    assert "Traceback" not in err
    assert list(out_dir.iterdir()) == []  # no DST, no hidden .partial


def test_convert_keeps_fps_robot_and_instruction_source_and_invents_no_rewards(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from collage.experiment.checks import _mismatches

    root = make_lerobot(tmp_path / "le")  # no rewards, no dones
    info = json.loads((root / "meta/info.json").read_text())
    (root / "meta/info.json").write_text(json.dumps({**info, "robot_type": "so100"}))
    dst = tmp_path / "le.hdf5"
    assert run(["convert", str(root), str(dst), "--to", "robomimic"], capsys)[0] == 0
    with h5py.File(dst) as f:  # robomimic still finds both; they say they were filled in
        assert f["data/demo_0/rewards"].attrs["filled"] and f["data/demo_0/dones"].attrs["filled"]
    back = open_dataset(dst)
    assert back.meta["fps"] == FPS and back.meta["fps_source"] == "meta/info.json (kept by convert)"
    assert back.meta["embodiment"] == "so100"
    assert back[0].rewards is None and back[0].dones is None
    code, out, _ = run(["info", str(dst), "--json"], capsys)
    j = json.loads(out)
    assert code == 0 and j["fps"] == FPS and j["extras"] == {}
    assert j["instruction_source"] == ["tasks in the episode metadata"]
    # The fps-mismatch check now sees the converted file's rate (20 Hz robosuite data).
    sim = write_robomimic(
        tmp_path / "sim.hdf5",
        [make_episode(0)],
        env_meta={"env_name": "Lift", "type": 1, "env_kwargs": {"control_freq": 20}},
    )
    _, soft = _mismatches(back, open_dataset(sim), (), (), 0)
    assert any(f"recorded at {FPS:g} vs 20 fps" in s for s in soft), soft
    # Converted again: the first source's facts stay, not "the robomimic file's".
    again = tmp_path / "again.hdf5"
    assert run(["convert", str(dst), str(again), "--to", "robomimic"], capsys)[0] == 0
    twice = open_dataset(again)
    assert twice.meta["fps_source"] == "meta/info.json (kept by convert)"
    assert twice.meta["source_meta"]["format"] == "lerobot-v2.1"
    # Real rewards stay real.
    rich = make_lerobot(tmp_path / "rich", rewards=True)
    out_rich = tmp_path / "rich.hdf5"
    assert run(["convert", str(rich), str(out_rich), "--to", "robomimic"], capsys)[0] == 0
    assert open_dataset(out_rich)[0].rewards is not None


def test_a_fallback_instruction_stays_a_fallback_after_convert(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    src = tmp_path / "pick_cube_demo.hdf5"
    with h5py.File(src, "w") as f:
        g = f.create_group("data/demo_0")
        g.create_dataset("actions", data=np.zeros((3, 2)))
        g.create_dataset("obs/eef_pos", data=np.zeros((3, 3)))
    dst = tmp_path / "out.hdf5"
    assert run(["convert", str(src), str(dst), "--to", "robomimic"], capsys)[0] == 0
    code, out, _ = run(["info", str(dst)], capsys)
    assert code == 0 and "instructions from: file name" in out and "problem_info" not in out


def test_robomimic_to_robomimic_keeps_the_obs_key_names(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    src = tmp_path / "src.hdf5"
    rng = np.random.default_rng(0)
    eef = rng.standard_normal((5, 3))
    with h5py.File(src, "w") as f:
        g = f.create_group("data/demo_0")
        g.create_dataset("actions", data=np.zeros((5, 7)))
        g.create_dataset("obs/robot0_eef_pos", data=eef)
        g.create_dataset("obs/robot0_joint_pos", data=np.ones((5, 7)))
    dst = tmp_path / "dst.hdf5"
    assert run(["convert", str(src), str(dst), "--to", "robomimic"], capsys)[0] == 0
    with h5py.File(dst) as f:
        assert sorted(f["data/demo_0/obs"]) == ["robot0_eef_pos", "robot0_joint_pos"]
    for options in ({}, {"ee_pos_keys": ("robot0_eef_pos",)}):  # a config naming the key
        ep = open_dataset(dst, **options)[0]
        np.testing.assert_allclose(ep.ee_pos, eef.astype(np.float32))
        assert sorted(ep.low_dim) == ["robot0_joint_pos"]
    assert open_dataset(dst).meta["ee_pos"] == {"keys": ["obs/robot0_eef_pos"], "from_state": False}


@pytest.mark.parametrize("layout", ["HxW", "HxWx1"])
def test_grayscale_frames_are_a_camera_read_as_three_equal_channels(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], layout: str
) -> None:
    gray = np.random.default_rng(0).integers(0, 256, (4, 5, 6), dtype=np.uint8)
    stored = gray if layout == "HxW" else gray[..., None]
    src = _raw_demo_file(tmp_path / "gray.hdf5", stored)
    code, out, _ = run(["info", str(src), "--json"], capsys)
    j = json.loads(out)
    assert code == 0 and j["cameras"]["agentview"]["rgb"] == [[5, 6, 3]], j["cameras"]
    assert "low_dim/agentview_image" not in j["keys"]
    ep = open_dataset(src, cameras=("agentview",))[0]
    assert ep.cameras["agentview"].rgb.shape == (4, 5, 6, 3)
    np.testing.assert_array_equal(ep.cameras["agentview"].rgb[2], np.stack([gray[2]] * 3, -1))
    dst = tmp_path / "gray-out.hdf5"
    assert run(["convert", str(src), str(dst), "--to", "robomimic"], capsys)[0] == 0
    with h5py.File(dst) as f:
        assert f["data/demo_0/obs/agentview_image"].shape == (4, 5, 6, 3)


def test_an_action_width_that_varies_is_found_when_the_data_is_opened(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    eps = [make_episode(i) for i in range(3)]
    eps[2].actions = eps[2].actions[:, :6]
    path = write_robomimic(tmp_path / "mixed.hdf5", eps)
    code, _, err = run(["info", str(path)], capsys)
    line = one_line_error(err)
    assert code == 2 and "actions differ in width inside the dataset (2 widths)" in line
    assert "data/demo_0 has [7]" in line and "data/demo_2 has [6]" in line, line
    assert len(open_dataset(path, episodes=parse_ranges("0-1"))) == 2  # one width: fine


def test_an_unreadable_folder_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from collage.data import open as data_open

    def denied(path: Path) -> None:  # what iterdir raises without read permission (not root)
        raise PermissionError(13, "Permission denied", str(path))

    monkeypatch.setattr(data_open, "_kinds_found", denied)
    code, _, err = run(["info", str(tmp_path)], capsys)
    assert code == 2
    assert one_line_error(err).endswith(f"{tmp_path}: cannot read the folder: Permission denied")
