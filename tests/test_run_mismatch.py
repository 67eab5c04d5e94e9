"""Mismatches before any work (issue 20, item 3): the config check compares every prior
dataset with the targets, on generated files that show each case."""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from collage.cli import main
from collage.data import Camera, Episode, open_dataset, write_robomimic
from collage.experiment.checks import _mismatches
from test_data_lerobot import make_v21
from test_data_robomimic import make_episode
from test_run_cli import TINY


def _episode(
    i: int, *, action_dim: int = 7, joints: int = 7, size: int = 8, instruction: str = "task 0"
) -> Episode:
    ep = make_episode(i, t=12, rich=False, instruction=instruction)
    rng = np.random.default_rng(100 + i)
    rgb = rng.integers(0, 256, (12, size, size + 2, 3), dtype=np.uint8)
    return dataclasses.replace(
        ep,
        actions=rng.standard_normal((12, action_dim)).astype(np.float32),
        low_dim={"joint_pos": rng.standard_normal((12, joints)).astype(np.float32)},
        cameras={"agentview": Camera(rgb=rgb)},
    )


def _folder(
    tmp: Path, methods: str, prior: dict, target: dict | None = None, model_extra: str = ""
) -> list[str]:
    write_robomimic(
        tmp / "prior.hdf5", [_episode(i, **prior, instruction=f"task {i % 2}") for i in range(4)]
    )
    write_robomimic(tmp / "target.hdf5", [_episode(10 + i, **(target or {})) for i in range(2)])
    text = TINY.format(methods=methods, run_extra="")
    text = text.replace('obs_keys = ["joint_pos"]', f'obs_keys = ["joint_pos"]\n{model_extra}')
    (tmp / "exp.toml").write_text(text)
    return ["run", str(tmp / "exp.toml"), "--run-dir", str(tmp / "run"), "--dry-run"]


def _error(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err
    lines = [ln for ln in err.strip().splitlines() if not ln.startswith("WARNING")]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def test_a_34d_action_prior_with_a_7d_target_fails_at_validation(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = _folder(tmp_path, '["bc", "visual"]', {"action_dim": 34})
    assert main(argv) == 2
    line = _error(capsys)
    assert "[data].prior[0] prior.hdf5 and [data].targets[0] target.hdf5 do not match" in line
    assert "actions are 34-d vs 7-d (prior vs target)" in line
    assert not (tmp_path / "run").exists()  # before any stage, before the run folder


def test_policy_keys_and_cameras_are_compared(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = _folder(
        tmp_path, '["visual"]', {"joints": 9, "size": 16}, model_extra='cameras = ["agentview"]'
    )
    assert main(argv) == 2
    line = _error(capsys)
    assert "obs key 'joint_pos' is 9-d vs 7-d" in line
    assert "camera 'agentview' is 16x18 vs 8x10" in line


def test_what_the_methods_tolerate_is_a_warning(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], caplog: pytest.LogCaptureFixture
) -> None:
    # Frames of another size, resized to one by image_size: training reads both.
    argv = _folder(
        tmp_path / "a",
        '["visual"]',
        {"size": 16},
        model_extra='cameras = ["agentview"]\nimage_size = 8',
    )
    with caplog.at_level(logging.WARNING):
        assert main(argv) == 0
    assert "camera 'agentview' is 16x18 vs 8x10 (both resized to 8x8)" in caplog.text
    caplog.clear()
    # BC trains on the target alone: the prior's actions are never read.
    argv = _folder(tmp_path / "b", '["bc"]', {"action_dim": 34})
    with caplog.at_level(logging.WARNING):
        assert main(argv) == 0
    assert "actions are 34-d vs 7-d (prior vs target)" in caplog.text
    capsys.readouterr()


def test_fps_where_the_format_records_it(tmp_path: Path) -> None:
    prior = make_v21(tmp_path / "prior")
    target = make_v21(tmp_path / "target")
    info = json.loads((target / "meta/info.json").read_text())
    info["fps"] = 15
    (target / "meta/info.json").write_text(json.dumps(info))
    hard, soft = _mismatches(open_dataset(prior), open_dataset(target), ["state"], ["top"], 0)
    assert hard == [] and len(soft) == 1 and "recorded at 10 vs 15 fps" in soft[0]
    same = _mismatches(open_dataset(prior), open_dataset(prior), ["state"], ["top"], 0)
    assert same == ([], [])
    h5 = write_robomimic(tmp_path / "a.hdf5", [make_episode(0)])  # no fps recorded
    assert _mismatches(open_dataset(h5), open_dataset(h5), ["joint_pos"], [], 0) == ([], [])


def test_absent_files_stop_the_run_before_any_stage(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    prior, target = make_v21(tmp_path / "prior"), make_v21(tmp_path / "target")
    # Another target: its actions are not copies of the prior's.
    for f in (target / "data/chunk-000").glob("*.parquet"):
        t = pq.read_table(f)
        acts = np.asarray(t.column("action").to_pylist(), np.float32) + 7
        pq.write_table(
            t.set_column(t.column_names.index("action"), "action", pa.array(acts.tolist())), f
        )
    (prior / "videos/chunk-000/observation.images.top/episode_000001.mp4").unlink()
    text = TINY.format(methods='["visual"]', run_extra="")
    text = (
        text.replace('"prior.hdf5"', f'"{prior}"')
        .replace('"target.hdf5"', f'"{target}"')
        .replace('obs_keys = ["joint_pos"]', 'obs_keys = ["state"]')
    )
    (tmp_path / "exp.toml").write_text(text)
    assert (
        main(["run", str(tmp_path / "exp.toml"), "--run-dir", str(tmp_path / "run"), "--dry-run"])
        == 2
    )
    line = _error(capsys)
    assert "1 file(s) absent for 1 episode(s): videos/chunk-000/observation.images.top/" in line
    assert "[data].cameras" in line and not (tmp_path / "run").exists()
