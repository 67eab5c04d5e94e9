"""`collage info` / `collage convert`, and bad input: one line naming the file, exit code 2."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from collage.cli import main
from collage.data import episode_fingerprint, open_dataset, write_robomimic
from collage.errors import UserError
from test_data_robomimic import make_episode

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


def run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = main(argv)
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture
def small(tmp_path: Path) -> Path:
    eps = [make_episode(i, t=4 + i, instruction=["open", "close"][i % 2]) for i in range(3)]
    for e in eps:
        e.provenance = None
    return write_robomimic(tmp_path / "small.hdf5", eps)


def test_info_json(small: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(["info", str(small), "--json"], capsys)
    assert code == 0
    j = json.loads(out)
    assert j["episodes"] == 3 and j["frames"] == 4 + 5 + 6
    assert j["tasks"] == {"open": 2, "close": 1}
    assert j["keys"]["actions"] == [[7]] and j["keys"]["low_dim/joint_pos"] == [[7]]
    cam = j["cameras"]["agentview"]
    assert cam["resolution"] == [[8, 10]] and cam["rgb"] == [[8, 10, 3]]
    assert cam["depth"] == [[8, 10]] and cam["episodes"] == 3


def test_info_text(small: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(["info", str(small)], capsys)
    assert code == 0
    assert "episodes: 3   frames: 15" in out
    assert "agentview: rgb 8x10x3" in out and "      2  open" in out


def test_convert_and_refuse_overwrite(
    small: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    dst = tmp_path / "out" / "conv.hdf5"
    code, out, _ = run(["convert", str(small), str(dst), "--to", "robomimic"], capsys)
    assert code == 0 and "wrote 3 episodes" in out
    a, b = open_dataset(small), open_dataset(dst)
    assert a.fingerprint == b.fingerprint
    code, _, err = run(["convert", str(small), str(dst), "--to", "robomimic"], capsys)
    assert code == 2 and "already exists" in err and str(dst) in err
    code, _, _ = run(["convert", str(small), str(dst), "--to", "robomimic", "--overwrite"], capsys)
    assert code == 0


def test_convert_real_lift_keeps_env_args(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    src = SHARED / "robomimic_lift" / "test.hdf5"
    if not src.exists():
        pytest.skip(f"real data not present at {src} (needs ../shared/data beside the checkout)")
    dst = tmp_path / "lift.hdf5"
    code, _, _ = run(
        ["convert", str(src), str(dst), "--to", "robomimic", "--camera", "agentview"], capsys
    )
    assert code == 0
    with h5py.File(dst) as f:
        assert json.loads(f["data"].attrs["env_args"])["env_name"] == "Lift"
        assert f["data"].attrs["total"] == 531
        assert sorted(k for k in f["data/demo_0/obs"] if k.endswith("_image")) == [
            "agentview_image"
        ]
    back = open_dataset(dst)[3]
    orig = open_dataset(src, cameras=("agentview",))[3]
    np.testing.assert_array_equal(
        back.cameras["agentview"].rgb[7], orig.cameras["agentview"].rgb[7]
    )
    # Provenance: where it came from (absolute) and what was read (its fingerprint).
    assert back.provenance == dataclasses.replace(
        orig.provenance, fingerprint=episode_fingerprint(orig)
    )
    assert back.provenance.source == str(src.absolute())


def _demo_file(path: Path, *, actions: np.ndarray | None, ee_steps: int | None = None) -> Path:
    with h5py.File(path, "w") as f:
        g = f.create_group("data/demo_0")
        if actions is not None:
            g.create_dataset("actions", data=actions)
        n = len(actions) if actions is not None else 3
        g.create_dataset("obs/ee_pos", data=np.zeros((ee_steps if ee_steps is not None else n, 3)))
    return path


def bad_inputs(tmp: Path) -> dict[str, tuple[Path, str]]:
    (tmp / "empty_dir").mkdir()
    (tmp / "notes.txt").write_text("hello")
    with h5py.File(tmp / "other.hdf5", "w") as f:
        f.create_dataset("x", data=[1])
    good = write_robomimic(tmp / "good.hdf5", [make_episode(0, rich=False)])
    data = good.read_bytes()
    (tmp / "truncated.hdf5").write_bytes(data[: len(data) // 3])
    (tmp / "garbage.hdf5").write_bytes(b"\0" * 4096)
    return {
        "missing path": (tmp / "nope.hdf5", "no such file"),
        "not a dataset": (tmp / "empty_dir", "not a dataset"),
        "unknown format": (tmp / "notes.txt", "unknown dataset format"),
        "no data group": (tmp / "other.hdf5", "not a robomimic"),
        "missing actions": (_demo_file(tmp / "noact.hdf5", actions=None), "missing required key"),
        "empty episode": (_demo_file(tmp / "empty.hdf5", actions=np.zeros((0, 7))), "empty"),
        "length mismatch": (
            _demo_file(tmp / "mismatch.hdf5", actions=np.zeros((5, 7)), ee_steps=4),
            "differ in length",
        ),
        "truncated": (tmp / "truncated.hdf5", "corrupt or truncated"),
        "corrupt": (tmp / "garbage.hdf5", "corrupt or truncated"),
    }


def test_bad_input_one_line_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for case, (path, message) in bad_inputs(tmp_path).items():
        with pytest.raises(UserError, match=message):
            open_dataset(path)
        code, out, err = run(["info", str(path)], capsys)
        assert code == 2, case
        assert out == "", case
        lines = err.strip().splitlines()
        assert len(lines) == 1 and str(path) in lines[0] and message in lines[0], (case, err)
        assert "Traceback" not in err


def test_failed_convert_leaves_no_output(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    src = tmp_path / "src"
    src.mkdir()
    write_robomimic(src / "a.hdf5", [make_episode(0, rich=False)])
    _demo_file(src / "b.hdf5", actions=np.zeros((5, 7)), ee_steps=4)
    out_dir = tmp_path / "out"
    code, _, err = run(["convert", str(src), str(out_dir / "x.hdf5"), "--to", "robomimic"], capsys)
    assert code == 2 and "b.hdf5" in err
    assert not out_dir.exists() or list(out_dir.iterdir()) == []


def test_unknown_open_dataset_option(small: Path) -> None:
    with pytest.raises(UserError, match="unknown option"):
        open_dataset(small, orientation="rotate-180")


def _all_layouts(tmp: Path) -> dict[str, Path]:
    from test_data_lerobot import make_v21, make_v30
    from test_data_rlds import droid_episode, make_rlds

    small = tmp / "robomimic.hdf5"
    write_robomimic(small, [make_episode(i, t=3 + i) for i in range(3)])
    return {
        "robomimic": small,
        "lerobot-v2.1": make_v21(tmp / "v21"),
        "lerobot-v3.0": make_v30(tmp / "v30"),
        "rlds": make_rlds(tmp / "rlds", [droid_episode(i, 3 + i) for i in range(3)]),
    }


def test_index_description_matches_built_episodes(tmp_path: Path) -> None:
    from collage.data.lazy import EpisodeInfo, LazyEpisodes

    for name, path in _all_layouts(tmp_path).items():
        ds = open_dataset(path)
        index = ds.meta["index"]
        assert isinstance(index, LazyEpisodes), name
        for i in range(len(ds)):
            assert index.info(i) == EpisodeInfo.of(ds[i]), (name, i)


def test_opening_and_info_read_no_pixels(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from collage.data import hdf5_reader, lerobot_reader, rlds_reader

    def no_pixels(*args: object, **kwargs: object) -> None:
        raise AssertionError("pixels were read")

    monkeypatch.setattr(hdf5_reader._Hdf5Source, "_read", no_pixels)
    monkeypatch.setattr(lerobot_reader, "decode_frames", no_pixels)
    monkeypatch.setattr(rlds_reader, "_decode_frame", no_pixels)
    for path in _all_layouts(tmp_path).values():
        ds = open_dataset(path)
        episodes = list(ds)  # building episodes keeps pixels lazy too
        assert all(ep.cameras for ep in episodes)
        code, out, _ = run(["info", str(path), "--json"], capsys)
        assert code == 0 and json.loads(out)["episodes"] == len(ds)


def test_datasets_pickle_for_worker_processes(tmp_path: Path) -> None:
    import pickle

    for name, path in _all_layouts(tmp_path).items():
        ds = open_dataset(path)
        assert len(ds[0]) > 0  # building an episode opens handles in the parent
        clone = pickle.loads(pickle.dumps(ds))
        a, b = ds[len(ds) - 1], clone[len(ds) - 1]
        np.testing.assert_array_equal(a.actions, b.actions)
        cam = next(iter(a.cameras))
        assert np.array_equal(a.cameras[cam].rgb[0], b.cameras[cam].rgb[0]), name


def test_convert_into_a_bad_place_is_one_line_and_writes_nothing(
    small: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    blocker = tmp_path / "afile"
    blocker.write_text("mine")
    folder = tmp_path / "folder"
    folder.mkdir()
    before = sorted(p.name for p in tmp_path.iterdir())
    for dst, extra, message in [
        (blocker / "x.hdf5", [], "afile is a file, not a folder"),  # parent is a file
        (folder, ["--overwrite"], "is a folder, expected a file path"),  # DST is a folder
    ]:
        code, out, err = run(["convert", str(small), str(dst), "--to", "robomimic", *extra], capsys)
        assert code == 2 and out == ""
        lines = err.strip().splitlines()
        assert len(lines) == 1 and message in lines[0] and "Traceback" not in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == before
    assert blocker.read_text() == "mine" and list(folder.iterdir()) == []
