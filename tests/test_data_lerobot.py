"""LeRobot v2.1 and v3.0: tiny synthetic datasets (parquet + mp4) written here, read back."""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from collage.data import episode_fingerprint, open_dataset, write_robomimic
from collage.errors import UserError

FPS = 10
H, W = 16, 24
TASKS = ["pick the red block", "open the drawer"]


def frame_value(episode: int, t: int) -> int:
    return (episode * 40 + t * 12) % 250


def write_video(path: Path, values: list[int]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as out:
        stream = out.add_stream("libx264", rate=FPS, options={"qp": "0", "g": "4"})
        stream.width, stream.height, stream.pix_fmt = W, H, "yuv420p"
        for v in values:
            img = np.full((H, W, 3), v, np.uint8)
            for packet in stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)


def features() -> dict:
    return {
        "action": {"dtype": "float32", "shape": [4], "names": None},
        "observation.state": {"dtype": "float32", "shape": [6], "names": None},
        "observation.images.top": {
            "dtype": "video",
            "shape": [H, W, 3],
            "names": ["height", "width", "channel"],
            "info": {"video.fps": FPS, "video.height": H, "video.width": W},
        },
        "timestamp": {"dtype": "float32", "shape": [1]},
        "frame_index": {"dtype": "int64", "shape": [1]},
        "episode_index": {"dtype": "int64", "shape": [1]},
        "index": {"dtype": "int64", "shape": [1]},
        "task_index": {"dtype": "int64", "shape": [1]},
    }


def episode_table(ep: int, length: int, start: int) -> pa.Table:
    t = np.arange(length)
    return pa.table(
        {
            "action": [[float(ep), float(i), 0.5, -1.0] for i in t],
            "observation.state": [[ep + 0.1 * i, 1.0, 2.0, 3.0, 4.0, 5.0] for i in t],
            "timestamp": pa.array(t / FPS, pa.float32()),
            "frame_index": t,
            "episode_index": np.full(length, ep),
            "index": start + t,
            "task_index": np.full(length, ep % 2),
        }
    )


LENGTHS = [5, 7, 6]


def make_v21(root: Path) -> Path:
    (root / "meta").mkdir(parents=True)
    info = {
        "codebase_version": "v2.1",
        "fps": FPS,
        "chunks_size": 1000,
        "total_episodes": len(LENGTHS),
        "total_frames": sum(LENGTHS),
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": (
            "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
        ),
        "features": features(),
    }
    (root / "meta" / "info.json").write_text(json.dumps(info))
    (root / "meta" / "tasks.jsonl").write_text(
        "\n".join(json.dumps({"task_index": i, "task": t}) for i, t in enumerate(TASKS))
    )
    eps, start = [], 0
    for ep, n in enumerate(LENGTHS):
        path = root / f"data/chunk-000/episode_{ep:06d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(episode_table(ep, n, start), path)
        write_video(
            root / f"videos/chunk-000/observation.images.top/episode_{ep:06d}.mp4",
            [frame_value(ep, i) for i in range(n)],
        )
        eps.append(json.dumps({"episode_index": ep, "tasks": [TASKS[ep % 2]], "length": n}))
        start += n
    (root / "meta" / "episodes.jsonl").write_text("\n".join(eps) + "\n")
    return root


def make_v30(root: Path, *, bad_timestamps: bool = False) -> Path:
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    info = {
        "codebase_version": "v3.0",
        "fps": FPS,
        "chunks_size": 1000,
        "total_episodes": len(LENGTHS),
        "total_frames": sum(LENGTHS),
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": features(),
    }
    (root / "meta" / "info.json").write_text(json.dumps(info))
    pq.write_table(
        pa.table({"task_index": [0, 1]}).append_column("__index_level_0__", pa.array(TASKS)),
        root / "meta" / "tasks.parquet",
    )
    tables, values, rows, start = [], [], [], 0
    for ep, n in enumerate(LENGTHS):
        tables.append(episode_table(ep, n, start))
        from_ts = start / FPS
        to_ts = (start + n + (2 if bad_timestamps and ep == 1 else 0)) / FPS
        rows.append(
            {
                "episode_index": ep,
                "tasks": [TASKS[ep % 2]],
                "length": n,
                "data/chunk_index": 0,
                "data/file_index": 0,
                "dataset_from_index": start,
                "dataset_to_index": start + n,
                "videos/observation.images.top/chunk_index": 0,
                "videos/observation.images.top/file_index": 0,
                "videos/observation.images.top/from_timestamp": from_ts,
                "videos/observation.images.top/to_timestamp": to_ts,
                "stats/action/mean": [0.0, 0.0, 0.0, 0.0],
            }
        )
        values += [frame_value(ep, i) for i in range(n)]
        start += n
    (root / "data" / "chunk-000").mkdir(parents=True)
    pq.write_table(pa.concat_tables(tables), root / "data/chunk-000/file-000.parquet")
    write_video(root / "videos/observation.images.top/chunk-000/file-000.mp4", values)
    pq.write_table(pa.Table.from_pylist(rows), root / "meta/episodes/chunk-000/file-000.parquet")
    return root


@pytest.fixture(scope="module")
def v21(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_v21(tmp_path_factory.mktemp("lerobot") / "v21")


@pytest.fixture(scope="module")
def v30(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_v30(tmp_path_factory.mktemp("lerobot") / "v30")


@pytest.mark.parametrize("which", ["v21", "v30"])
def test_reads_episodes_tasks_arrays_and_frames(which: str, request: pytest.FixtureRequest) -> None:
    root = request.getfixturevalue(which)
    ds = open_dataset(root)
    assert ds.format.startswith("lerobot-v")
    assert len(ds) == 3
    assert list(ds.lengths()) == LENGTHS
    assert ds.task_counts() == {TASKS[0]: 2, TASKS[1]: 1}
    # what a policy trained on it records for a robot (collage.policy.interface)
    assert ds.meta["action_key"] == "action" and ds.meta["action_names"] is None
    assert ds.meta["fps"] == FPS
    for ep_idx, ep in enumerate(ds):
        n = LENGTHS[ep_idx]
        assert ep.key == f"episode_{ep_idx:06d}"
        assert ep.instruction == TASKS[ep_idx % 2]
        assert ep.actions.shape == (n, 4) and ep.actions.dtype == np.float32
        np.testing.assert_array_equal(ep.actions[:, 1], np.arange(n))
        np.testing.assert_allclose(ep.ee_pos[:, 0], ep_idx + 0.1 * np.arange(n), rtol=1e-6)
        np.testing.assert_array_equal(ep.ee_pos[:, 1:], np.tile([1.0, 2.0], (n, 1)))
        assert ep.low_dim["state"].shape == (n, 6)
        rgb = ep.cameras["top"].rgb
        assert rgb.shape == (n, H, W, 3) and ep.cameras["top"].resolution == (H, W)
        picked = rgb[np.array([n - 1, 0, 2])]
        assert picked.shape == (3, H, W, 3)
        for got, t in zip(picked, [n - 1, 0, 2], strict=True):
            assert abs(float(got.mean()) - frame_value(ep_idx, t)) < 3
        assert abs(float(rgb[1].mean()) - frame_value(ep_idx, 1)) < 3


def test_convert_lerobot_to_robomimic(v30: Path, tmp_path: Path) -> None:
    src = open_dataset(v30)
    out = write_robomimic(tmp_path / "conv.hdf5", src)
    back = open_dataset(out)
    assert back.task_counts() == src.task_counts()
    for a, b in zip(src, back, strict=True):
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(
            np.asarray(a.cameras["top"].rgb), np.asarray(b.cameras["top"].rgb)
        )
        assert b.provenance == dataclasses.replace(a.provenance, fingerprint=episode_fingerprint(a))


def test_camera_selection_and_orientation(v21: Path) -> None:
    ds = open_dataset(v21, cameras=("top",), image_orientation="rotate-180")
    assert ds[0].cameras["top"].rgb[0].shape == (H, W, 3)
    with pytest.raises(UserError, match="camera"):
        open_dataset(v21, cameras=("wrist",))


def test_video_length_mismatch_is_reported(tmp_path: Path) -> None:
    root = make_v30(tmp_path / "bad", bad_timestamps=True)
    with pytest.raises(UserError, match=r"spans 9 frames .* 7 rows .* more than one frame"):
        open_dataset(root)


def test_missing_action_and_bad_version(tmp_path: Path) -> None:
    root = make_v21(tmp_path / "x")
    info = json.loads((root / "meta/info.json").read_text())
    info["features"].pop("action")
    (root / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(UserError, match="missing required key"):
        open_dataset(root)
    info["codebase_version"] = "v1.6"
    (root / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(UserError, match="codebase_version"):
        open_dataset(root)


def test_missing_data_file_names_the_file(v21: Path, tmp_path: Path) -> None:
    import shutil

    root = tmp_path / "copy"
    shutil.copytree(v21, root)
    (root / "data/chunk-000/episode_000001.parquet").unlink()
    ds = open_dataset(root)
    with pytest.raises(UserError, match=r"episode_000001\.parquet"):
        ds[1]


def test_v30_task_from_task_index_when_episodes_lack_tasks(tmp_path: Path) -> None:
    root = make_v30(tmp_path / "notasks")
    meta = root / "meta/episodes/chunk-000/file-000.parquet"
    pq.write_table(pq.read_table(meta).drop_columns(["tasks"]), meta)
    ds = open_dataset(root)
    assert [ep.instruction for ep in ds] == [TASKS[0], TASKS[1], TASKS[0]]
    assert ds.task_counts() == {TASKS[0]: 2, TASKS[1]: 1}


@pytest.mark.parametrize("damage", ["empty", "truncated", "garbage", "no-index"])
def test_damaged_v30_episode_metadata_is_one_line(
    v30: Path, tmp_path: Path, damage: str, capsys: pytest.CaptureFixture[str]
) -> None:
    import shutil

    from collage.cli import main

    root = tmp_path / "copy"
    shutil.copytree(v30, root)
    meta = root / "meta/episodes/chunk-000/file-000.parquet"
    data = meta.read_bytes()
    if damage == "no-index":
        pq.write_table(pq.read_table(meta).drop_columns(["episode_index"]), meta)
    else:
        meta.write_bytes(
            {
                "empty": b"",
                "truncated": data[: len(data) // 2],
                "garbage": b"not a parquet file at all\n" * 40,
            }[damage]
        )
    for argv in (
        ["info", str(root)],
        ["convert", str(root), str(tmp_path / "out.hdf5"), "--to", "robomimic"],
    ):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
        assert str(meta) in err, err
    assert not (tmp_path / "out.hdf5").exists()


def test_action_names_are_read_from_either_form_info_json_uses() -> None:
    from collage.data.lerobot_reader import _names

    assert _names({"names": ["x", "y"]}) == ("x", "y")
    assert _names({"names": {"motors": ["shoulder", "elbow"]}}) == ("shoulder", "elbow")
    assert _names({"names": None}) is None and _names({}) is None
    assert _names({"names": {"a": ["x"], "b": ["y"]}}) is None  # ambiguous: not guessed


def test_the_robot_type_is_the_datasets_embodiment(tmp_path: Path) -> None:
    root = make_v21(tmp_path / "robot")
    assert open_dataset(root).meta["embodiment"] == ""  # info.json without robot_type
    info = json.loads((root / "meta/info.json").read_text())
    info["robot_type"] = "so100"
    (root / "meta/info.json").write_text(json.dumps(info))
    assert open_dataset(root).meta["embodiment"] == "so100"


LFS_POINTER = (
    "version https://git-lfs.github.com/spec/v1\n"
    "oid sha256:4d7a214614ab2935c943f9e0ff69d22eadbb8f32b1258daaa5e19ca2d5a3a5b8\n"
    "size 123456\n"
)


def test_git_lfs_pointers_are_missing_files_with_the_hint(v30: Path, tmp_path: Path) -> None:
    import shutil

    from collage.data.lfs import is_pointer

    root = tmp_path / "ds"
    shutil.copytree(v30, root)
    video = next((root / "videos").rglob("*.mp4"))
    video.write_text(LFS_POINTER)  # a clone without `git lfs pull`
    assert is_pointer(video) and not is_pointer(root / "meta" / "info.json")
    ds = open_dataset(root)
    assert ds.meta["missing_files"] and str(video) in str(ds.meta["missing_files"])
    from collage.data.summary import missing_text

    assert "(1 of them Git LFS pointers: run `git lfs pull`" in (missing_text(ds) or "")
    with pytest.raises(UserError, match=r"a Git LFS pointer, not the data \(run `git lfs pull`"):
        ds[0].cameras["top"].rgb[0]
    # the data rows as pointers: those episodes are absent, and skippable
    data = next((root / "data").rglob("*.parquet"))
    data.write_text(LFS_POINTER)
    with pytest.raises(UserError, match="leaves no episode"):
        open_dataset(root, skip_missing=True)


def test_a_folder_that_is_not_lerobot_says_so(tmp_path: Path) -> None:
    (tmp_path / "meta").mkdir()
    (tmp_path / "meta" / "info.json").write_text(json.dumps({"name": "something else"}))
    with pytest.raises(
        UserError,
        match=r"not a LeRobot dataset \(its meta/info.json has no "
        "codebase_version",
    ):
        open_dataset(tmp_path)


def test_an_hdf5_lfs_pointer_is_named_as_one(tmp_path: Path) -> None:
    pointer = tmp_path / "demo.hdf5"
    pointer.write_text(LFS_POINTER)
    with pytest.raises(UserError, match=r"demo.hdf5: a Git LFS pointer, not the data"):
        open_dataset(pointer)
    folder = tmp_path / "many"
    folder.mkdir()
    (folder / "a.hdf5").write_text(LFS_POINTER)
    with pytest.raises(UserError, match=r"a.hdf5: a Git LFS pointer"):
        open_dataset(folder)


# ------------------------------------------------------------------ hostile metadata


def edit_info(root: Path, change: dict) -> Path:
    info = json.loads((root / "meta/info.json").read_text())
    info.update(change)
    (root / "meta/info.json").write_text(json.dumps(info))
    return root


def cli_error(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    from collage.cli import main

    assert main(argv) == 2
    err = capsys.readouterr().err
    lines = [ln for ln in err.strip().splitlines() if not ln.startswith("WARNING")]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def test_a_v30_row_range_shifted_into_the_next_episode_is_refused(
    v30: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import shutil

    root = tmp_path / "shifted"
    shutil.copytree(v30, root)
    meta = root / "meta/episodes/chunk-000/file-000.parquet"
    rows = pq.read_table(meta).to_pylist()
    rows[0]["dataset_from_index"] += LENGTHS[0]  # rows 5..9: episode 1's
    rows[0]["dataset_to_index"] += LENGTHS[0]
    pq.write_table(pa.Table.from_pylist(rows), meta)
    ds = open_dataset(root)
    data = str(root / "data/chunk-000/file-000.parquet")
    with pytest.raises(UserError, match=r"episode 0: its rows 5\.\.9 in meta/episodes .* 1 by"):
        ds[0]
    assert ds[1].actions.shape == (LENGTHS[1], 4)  # the others still read
    line = cli_error(["convert", str(root), str(tmp_path / "o.hdf5"), "--to", "robomimic"], capsys)
    assert data in line and "episode 0" in line
    assert not (tmp_path / "o.hdf5").exists()


def test_a_v30_length_unlike_its_row_range_is_refused(v30: Path, tmp_path: Path) -> None:
    import shutil

    root = tmp_path / "long"
    shutil.copytree(v30, root)
    meta = root / "meta/episodes/chunk-000/file-000.parquet"
    rows = pq.read_table(meta).to_pylist()
    rows[2]["length"] = 2**60  # not allocated, not summed: refused when opening
    pq.write_table(pa.Table.from_pylist(rows), meta)
    with pytest.raises(UserError, match=r"episode 2: .* length 1152921504606846976 but rows 12 to"):
        open_dataset(root)


def test_a_v21_data_file_of_another_episode_is_refused(v21: Path, tmp_path: Path) -> None:
    import shutil

    root = tmp_path / "swapped"
    shutil.copytree(v21, root)
    a, b = (root / f"data/chunk-000/episode_00000{i}.parquet" for i in (0, 1))
    tmp = a.with_suffix(".tmp")
    a.rename(tmp), b.rename(a), tmp.rename(b)
    with pytest.raises(UserError, match=r"episode_000000\.parquet: episode 0: its data file .* 1"):
        open_dataset(root)[0]


@pytest.mark.parametrize(
    ("template", "said"),
    [
        (
            "../outside/episode_{episode_index:06d}.parquet",
            r"outside the dataset folder .*with \.\.",
        ),
        ("/etc/episode_{episode_index:06d}.parquet", r"outside the dataset folder .*absolute"),
    ],
)
def test_a_template_leaving_the_dataset_is_refused(
    v21: Path, tmp_path: Path, template: str, said: str, capsys: pytest.CaptureFixture[str]
) -> None:
    import shutil

    root = tmp_path / "ds"
    shutil.copytree(v21, root)
    edit_info(root, {"data_path": template})
    line = cli_error(["info", str(root)], capsys)
    assert re.search(f"data_path template {re.escape(repr(template))} gives .*{said}", line), line
    # the reader option is checked the same way
    edit_info(root, {"data_path": None})
    with pytest.raises(UserError, match=r"data_path_template \(reader option\).*outside"):
        open_dataset(root, data_path_template=template)


def test_a_symlink_out_of_the_dataset_is_refused_one_inside_is_read(
    v21: Path, tmp_path: Path
) -> None:
    import shutil

    root = tmp_path / "ds"
    shutil.copytree(v21, root)
    video = root / "videos/chunk-000/observation.images.top/episode_000001.mp4"
    outside = tmp_path / "elsewhere.mp4"
    video.rename(outside)
    video.symlink_to(outside)
    with pytest.raises(UserError, match=r"video_path template .* a symlink to .*elsewhere\.mp4"):
        open_dataset(root)
    video.unlink()
    inside = root / "spare.mp4"
    outside.rename(inside)
    video.symlink_to(inside)
    assert open_dataset(root)[1].cameras["top"].rgb[0].shape == (H, W, 3)


def test_a_hugging_face_hub_snapshot_reads_through_its_blob_links(
    v21: Path, tmp_path: Path
) -> None:
    repo = tmp_path / "datasets--lab--tiny"
    snapshot = repo / "snapshots" / "0123abc"
    blobs = repo / "blobs"
    blobs.mkdir(parents=True)
    for src in sorted(p for p in v21.rglob("*") if p.is_file()):
        dst = snapshot / src.relative_to(v21)
        dst.parent.mkdir(parents=True, exist_ok=True)
        blob = blobs / f"{len(list(blobs.iterdir())):04d}"
        shutil_copy(src, blob)
        dst.symlink_to(blob)
    ds = open_dataset(snapshot)
    assert len(ds) == 3 and ds[2].actions.shape == (LENGTHS[2], 4)


def shutil_copy(src: Path, dst: Path) -> None:
    import shutil

    shutil.copyfile(src, dst)


@pytest.mark.parametrize(
    ("top", "feats", "said"),
    [
        ({"data_path": "data/{nope}.parquet"}, {}, r"data_path template .* unknown field \{nope\}"),
        ({"video_path": "videos/{video_key}/{0}.mp4"}, {}, r"video_path template .* unknown field"),
        ({"fps": "fast"}, {}, r"'fps' is 'fast', not a positive number"),
        ({"fps": 0}, {}, r"'fps' is 0, not a positive number"),
        ({"fps": -30}, {}, r"'fps' is -30, not a positive number"),
        ({"chunks_size": "many"}, {}, r"chunks_size 'many' is not > 0"),
        ({"features": ["action"]}, {}, r"'features' is not an object"),
        ({}, {"action": {"dtype": "string", "shape": [1]}}, r"action feature action has dtype"),
        (
            {},
            {"observation.state": {"dtype": "float32", "shape": [44, 100000, 100000, 3]}},
            r"feature observation.state declares shape \[44, 100000, 100000, 3\] .* more than",
        ),
        (
            {},
            {"observation.state": {"dtype": "float32", "shape": ["six"]}},
            r"feature observation.state has shape \['six'\], not a list of sizes",
        ),
        (
            {},
            {"observation.images.top": {"dtype": "image", "shape": [100000, 100000, 3]}},
            r"camera feature observation.images.top declares frames of 100000x100000x3",
        ),
    ],
)
def test_hostile_info_json_is_one_line(
    v21: Path,
    tmp_path: Path,
    top: dict,
    feats: dict,
    said: str,
    capsys: pytest.CaptureFixture[str],
) -> None:
    import shutil

    root = tmp_path / "ds"
    shutil.copytree(v21, root)
    info = json.loads((root / "meta/info.json").read_text())
    info["features"].update(feats)
    info.update(top)
    (root / "meta/info.json").write_text(json.dumps(info))
    for argv in (
        ["info", str(root)],
        ["convert", str(root), str(tmp_path / "o.hdf5"), "--to", "robomimic"],
    ):
        assert re.search(said, cli_error(argv, capsys))
    assert not (tmp_path / "o.hdf5").exists()


@pytest.mark.parametrize(
    ("action", "said"),
    [
        (pa.array([["a", "b", "c", "d"]] * 5), r"column action holds string values, not numbers"),
        (pa.array(["fast"] * 5), r"column action holds string values, not numbers"),
        # 4+3+5+4+4 values: as many as 5 rows of 4, so only the row lengths tell
        (
            pa.array([[0.0] * 4, [0.0] * 3, [0.0] * 5, [0.0] * 4, [0.0] * 4]),
            r"column action has ragged rows \(row 0 holds 4 values, row 1 3\)",
        ),
        (pa.array([[0.0] * 3] * 5), r"column action holds 3 values per row, .* shape \[4\]"),
    ],
)
def test_bad_data_columns_name_the_file_and_the_column(
    v21: Path, tmp_path: Path, action: pa.Array, said: str, capsys: pytest.CaptureFixture[str]
) -> None:
    import shutil

    root = tmp_path / "ds"
    shutil.copytree(v21, root)
    path = root / "data/chunk-000/episode_000000.parquet"
    table = pq.read_table(path)
    pq.write_table(table.set_column(table.column_names.index("action"), "action", action), path)
    line = cli_error(["convert", str(root), str(tmp_path / "o.hdf5"), "--to", "robomimic"], capsys)
    assert line.startswith(f"{path}: ") or str(path) in line, line
    assert re.search(said, line), line
    assert not (tmp_path / "o.hdf5").exists()


# ------------------------------------------------------------------ absent files


def test_v30_absent_files_are_counted_once_per_file(
    v30: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import shutil

    from collage.cli import main

    root = tmp_path / "ds"
    shutil.copytree(v30, root)
    video = root / "videos/observation.images.top/chunk-000/file-000.mp4"
    video.unlink()  # every episode's frames
    assert main(["info", str(root), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["missing_files"] == [str(video)]  # the list: absolute paths
    text = doc["notes"]["missing"]
    assert text.startswith("1 file(s) absent for 3 episode(s): videos/"), text
    (root / "data/chunk-000/file-000.parquet").unlink()
    assert main(["info", str(root), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert sorted(doc["missing_files"]) == [
        str(root / "data/chunk-000/file-000.parquet"),
        str(video),
    ]
    text = doc["notes"]["missing"]
    assert text.startswith(
        "2 file(s) absent for 3 episode(s): data/chunk-000/file-000.parquet, "
        "videos/observation.images.top/chunk-000/file-000.mp4;"
    ), text


def test_advice_for_absent_files_matches_what_is_absent(
    v21: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import shutil

    root = tmp_path / "ds"
    shutil.copytree(v21, root)
    dst = str(tmp_path / "o.hdf5")
    video = root / "videos/chunk-000/observation.images.top/episode_000001.mp4"
    video.rename(tmp_path / "kept.mp4")
    line = cli_error(["convert", str(root), dst, "--to", "robomimic"], capsys)
    assert (
        "--no-cameras or --camera reads without the cameras whose videos are absent (top)" in line
    )
    (tmp_path / "kept.mp4").rename(video)
    (root / "data/chunk-000/episode_000001.parquet").unlink()  # --no-cameras fails alike
    line = cli_error(["convert", str(root), dst, "--to", "robomimic"], capsys)
    assert "--skip-missing leaves those episodes out" in line
    assert "--no-cameras" not in line and "--camera" not in line, line
    assert "1 data file(s) are absent, and no camera choice reads those" in line
    for path in (root / "data/chunk-000").iterdir():
        path.unlink()
    with pytest.raises(UserError, match="leaves no episode") as err:
        open_dataset(root, skip_missing=True)
    assert "--no-cameras" not in str(err.value) and "3 data file(s) absent" in str(err.value)


GR00T_DATA = "data/chunk-{episode_index:03d}/episode_{episode_index:06d}.parquet"


def test_a_wrong_template_says_where_the_files_lie_and_can_be_replaced(
    v21: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import shutil

    from collage.cli import main
    from collage.experiment.config import DataEntry

    root = tmp_path / "gr00t"
    shutil.copytree(v21, root)
    edit_info(root, {"data_path": GR00T_DATA})  # episode 1 at chunk-001: every file is in 000
    assert main(["info", str(root)]) == 0
    line = next(ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("MISSING"))
    assert "2 file(s) absent for 2 episode(s): data/chunk-001/episode_000001.parquet" in line
    assert (
        "files of those names lie elsewhere in the dataset: data/chunk-000/episode_000001.parquet,"
        " data/chunk-000/episode_000002.parquet (a wrong data_path template? --data-path-template"
        " replaces it)" in line
    )
    fixed = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
    assert main(["info", str(root), "--json", "--data-path-template", fixed]) == 0
    assert json.loads(capsys.readouterr().out)["missing_files"] == []
    # a [data] entry takes the same key
    entry = DataEntry(path=str(root), data_path_template=fixed)
    ds = open_dataset(root, **entry.reader_fields())
    assert not ds.meta["missing_files"] and ds[2].actions.shape == (LENGTHS[2], 4)
    assert DataEntry(path=str(root)).reader_fields() == {}  # a plain path: its key stays
    wrong_video = "videos/chunk-{episode_index:03d}/{video_key}/episode_{episode_index:06d}.mp4"
    ds = open_dataset(root, data_path_template=fixed, video_path_template=wrong_video)
    assert ds.meta["missing_hint"].endswith(
        "observation.images.top/episode_000002.mp4 (a wrong video_path template? "
        "--video-path-template replaces it)"
    )
    # a camera's absent videos are not "found" in another camera's folder
    gone = root / "videos/chunk-000/observation.images.top/episode_000000.mp4"
    other = root / "videos/chunk-000/observation.images.wrist/episode_000000.mp4"
    other.parent.mkdir()
    gone.rename(other)
    assert open_dataset(root, data_path_template=fixed).meta["missing_hint"] is None
