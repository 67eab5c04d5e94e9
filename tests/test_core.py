"""The shared data model, atomic writes and the CLI's error contract."""

from __future__ import annotations

import numpy as np
import pytest

from collage.atomic import atomic_dir, atomic_file
from collage.cli import main
from collage.data.episode import Camera, Dataset, Episode, LazyArray, Provenance
from collage.errors import UserError


def _episode(key: str = "demo_0", t: int = 6, seed: int = 0) -> Episode:
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 255, (t, 8, 8, 3), dtype=np.uint8)
    calls: list[object] = []

    def load(index: object) -> np.ndarray:
        calls.append(index)
        return rgb[index]

    return Episode(
        key=key,
        instruction="open the drawer",
        actions=rng.normal(size=(t, 4)).astype(np.float32),
        ee_pos=rng.normal(size=(t, 3)).astype(np.float32),
        low_dim={"state": rng.normal(size=(t, 5)).astype(np.float32)},
        cameras={"front": Camera(rgb=LazyArray(rgb.shape, np.uint8, load))},
        provenance=Provenance(source="mem", episode_key=key, task="drawer-open"),
    )


def test_lazy_array_loads_only_on_index() -> None:
    ep = _episode()
    cam = ep.cameras["front"]
    assert cam.resolution == (8, 8)
    assert cam.rgb is not None and cam.rgb.shape == (6, 8, 8, 3)
    assert cam.rgb[2].shape == (8, 8, 3)
    assert np.asarray(cam.rgb).shape == (6, 8, 8, 3)


def test_fingerprint_is_stable_and_content_sensitive() -> None:
    a = Dataset([_episode("a"), _episode("b", seed=1)])
    b = Dataset([_episode("a"), _episode("b", seed=1)])
    assert a.fingerprint == b.fingerprint
    changed = _episode("b", seed=1)
    changed.actions[3, 1] += 1e-3
    assert Dataset([_episode("a"), changed]).fingerprint != a.fingerprint
    assert a.task_counts() == {"drawer-open": 2}
    assert list(a.lengths()) == [6, 6]


def test_atomic_file_leaves_nothing_on_failure(tmp_path) -> None:
    dst = tmp_path / "out.bin"
    with pytest.raises(RuntimeError), atomic_file(dst) as tmp:
        tmp.write_bytes(b"half")
        raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []
    with atomic_file(dst) as tmp:
        tmp.write_bytes(b"whole")
    assert dst.read_bytes() == b"whole"
    with pytest.raises(UserError), atomic_file(dst):
        pass
    assert dst.read_bytes() == b"whole"


def test_atomic_dir_replaces_only_on_success(tmp_path) -> None:
    dst = tmp_path / "set"
    with atomic_dir(dst) as tmp:
        (tmp / "a").write_text("1")
    with pytest.raises(RuntimeError), atomic_dir(dst, overwrite=True) as tmp:
        (tmp / "b").write_text("2")
        raise RuntimeError("boom")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["set"]
    assert sorted(p.name for p in dst.iterdir()) == ["a"]


def test_cli_help_and_unknown_command(capsys) -> None:
    assert main(["--help"]) == 0
    assert "COLLAGE" in capsys.readouterr().out
    assert main(["no-such-command"]) == 2


def test_fingerprint_covers_every_frame_of_an_unlocated_stream() -> None:
    # A stream whose reader gives no stored location is hashed frame by frame (all of
    # them), never by a sample: a change in a middle frame changes the fingerprint.
    before = Dataset([_episode()]).fingerprint
    ep = _episode()
    rgb = np.asarray(ep.cameras["front"].rgb).copy()
    rgb[2, 4, 4, 0] ^= 1
    ep.cameras["front"].rgb = LazyArray(rgb.shape, np.uint8, lambda i: rgb[i])
    assert Dataset([ep]).fingerprint != before
    assert Dataset([ep]).fingerprint_of(["instruction"]) == Dataset([_episode()]).fingerprint_of(
        ["instruction"]
    )


def test_atomic_outputs_refuse_bad_places_as_user_errors(tmp_path) -> None:
    blocker = tmp_path / "afile"
    blocker.write_text("mine")
    with (
        pytest.raises(UserError, match="afile is a file, not a folder"),
        atomic_file(blocker / "out.bin"),
    ):
        pass
    with pytest.raises(UserError, match="is a folder"), atomic_file(tmp_path, overwrite=True):
        pass
    with pytest.raises(UserError, match="is a file"), atomic_dir(blocker, overwrite=True):
        pass
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile"]
    assert blocker.read_text() == "mine"


def test_atomic_outputs_get_the_usual_permissions(tmp_path) -> None:
    import os

    mask = os.umask(0o022)
    try:
        with atomic_file(tmp_path / "f") as tmp:
            tmp.write_text("x")
        with atomic_dir(tmp_path / "d") as tmp:
            pass
    finally:
        os.umask(mask)
    assert (tmp_path / "f").stat().st_mode & 0o777 == 0o644  # not mkstemp's 0600
    assert (tmp_path / "d").stat().st_mode & 0o777 == 0o755


def test_cli_prints_a_multi_line_user_error_on_one_line(monkeypatch, capsys) -> None:
    def boom(**_: object) -> None:
        raise UserError("model.pt: not readable (first line\n  second line)")

    monkeypatch.setattr("collage.features.list_encoders", boom)
    assert main(["encoders"]) == 2
    err = capsys.readouterr().err
    assert err == "collage: error: model.pt: not readable (first line second line)\n"


def test_sigterm_mid_write_unwinds_and_removes_the_temporary_file(
    tmp_path, monkeypatch, capsys
) -> None:
    import os
    import signal
    import time

    import collage.data

    def killed_mid_write(dst, ds, **_: object) -> None:
        with atomic_file(dst) as tmp:
            tmp.write_bytes(b"half")
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)  # the handler raises here
        raise AssertionError("not interrupted")

    src = tmp_path / "src.hdf5"
    collage.data.write_robomimic(src, [_episode()])
    monkeypatch.setattr(collage.data, "write_robomimic", killed_mid_write)
    before = signal.getsignal(signal.SIGTERM)
    assert main(["convert", str(src), str(tmp_path / "out.hdf5"), "--to", "robomimic"]) == 130
    assert sorted(p.name for p in tmp_path.iterdir()) == ["src.hdf5"]
    assert signal.getsignal(signal.SIGTERM) == before  # restored after the command
    assert "Traceback" not in capsys.readouterr().err
