"""The embedding store: layout, reuse, staleness, camera selection, and bitwise-identical
resume after kill -9 (a subprocess SIGKILLed mid-run)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from collage.data.episode import Dataset
from collage.errors import UserError
from collage.features import embed_dataset, get_encoder, read_meta, store_dir
from features_helpers import make_dataset, make_episode, one_torch_thread

HERE = Path(__file__).resolve().parent
WORKER = HERE / "features_store_worker.py"


@pytest.fixture(autouse=True, scope="module")
def _one_thread():  # type: ignore[no-untyped-def]
    yield from one_torch_thread()


@pytest.fixture(scope="module")
def visual():  # type: ignore[no-untyped-def]
    return get_encoder("visual", image_size=32)


def test_store_layout_and_reuse(tmp_path, visual) -> None:
    ds = make_dataset(3, t=5)
    emb = embed_dataset(ds, visual, tmp_path, batch_size=4, shard_rows=4, progress=False)
    root = store_dir(tmp_path, ds, visual)
    assert isinstance(emb.vectors, np.memmap) and not emb.vectors.flags.writeable
    assert emb.vectors.shape == (int(ds.lengths().sum()), 1280)
    assert emb.offsets.tolist() == [0, 5, 11, 18] and emb.episode_keys == ("ep0", "ep1", "ep2")
    assert emb.encoder_id == visual.id and emb.dataset_fingerprint == ds.fingerprint_of(["rgb"])
    for i, ep in enumerate(ds):
        np.testing.assert_allclose(emb.episode(i), visual.encode_episode(ep), atol=1e-5)
    meta = read_meta(root)
    assert meta["encoder"]["config"]["image_size"] == 32 and meta["modality"] == "visual"
    assert sorted(p.name for p in root.iterdir()) == [
        ".lock",
        "checksums.json",
        "meta.json",
        "plan.json",
        "vectors.npy",
    ]
    # A second call reads the finished store: no recomputation, no rewrite.
    mtime = (root / "vectors.npy").stat().st_mtime_ns
    again = embed_dataset(ds, visual, tmp_path, batch_size=4, shard_rows=4, progress=False)
    np.testing.assert_array_equal(again.vectors, emb.vectors)
    assert (root / "vectors.npy").stat().st_mtime_ns == mtime


def test_changed_dataset_or_encoder_never_reuses_vectors(tmp_path, visual) -> None:
    ds = make_dataset(2, t=4)
    base = embed_dataset(ds, visual, tmp_path, progress=False)
    changed = make_dataset(2, t=4)
    rgb = changed[1].cameras["cam0"].rgb
    rgb[0] = 255 - rgb[0]  # new pixels in frame 0 of episode 1
    new = embed_dataset(changed, visual, tmp_path, progress=False)
    assert new.dataset_fingerprint != base.dataset_fingerprint
    assert store_dir(tmp_path, changed, visual) != store_dir(tmp_path, ds, visual)
    assert not np.array_equal(new.episode(1)[0], base.episode(1)[0])
    np.testing.assert_array_equal(new.episode(0), base.episode(0))
    bigger = get_encoder("visual", image_size=48)
    other = embed_dataset(ds, bigger, tmp_path, progress=False)
    assert other.encoder_id != base.encoder_id
    assert store_dir(tmp_path, ds, bigger) != store_dir(tmp_path, ds, visual)
    assert not np.allclose(other.vectors, base.vectors)
    assert len(list(tmp_path.iterdir())) == 3


def test_cameras_are_selectable_and_averaged(tmp_path, visual) -> None:
    ds = Dataset([make_episode(i, t=3, cameras=2) for i in range(2)])
    both = embed_dataset(ds, visual, tmp_path, batch_size=5, progress=False)
    one = embed_dataset(ds, visual, tmp_path, cameras=["cam1"], batch_size=5, progress=False)
    zero = embed_dataset(ds, visual, tmp_path, cameras=["cam0"], batch_size=5, progress=False)
    np.testing.assert_allclose(both.vectors, (one.vectors + zero.vectors) / 2, atol=1e-5)
    assert read_meta(store_dir(tmp_path, ds, visual, ["cam1"]))["cameras"] == ["cam1"]
    with pytest.raises(UserError, match="--embed-camera top"):
        embed_dataset(ds, visual, tmp_path, cameras=["top"], progress=False)


def test_language_store_has_one_row_per_episode(tmp_path) -> None:
    enc = get_encoder("language")
    ds = Dataset(
        [
            make_episode(0, instruction="open the drawer"),
            make_episode(1, instruction="close the drawer"),
        ]
    )
    emb = embed_dataset(ds, enc, tmp_path, progress=False)
    assert emb.per_episode and emb.vectors.shape == (2, 384)
    assert emb.offsets.tolist() == [0, 1, 2]
    np.testing.assert_allclose(
        emb.vectors, enc.encode_texts(["open the drawer", "close the drawer"]), atol=1e-6
    )


def test_untrained_encoder_is_refused(tmp_path) -> None:
    enc = get_encoder("state", hidden=8, latent_dim=4)
    with pytest.raises(UserError, match="not trained"):
        embed_dataset(make_dataset(1), enc, tmp_path, progress=False)


def _run_worker(cache: Path, delay: float) -> subprocess.Popen[bytes]:
    env = {**os.environ, "PYTHONHASHSEED": "0"}
    return subprocess.Popen(
        [sys.executable, str(WORKER), str(cache), str(delay)], env=env, stderr=subprocess.PIPE
    )


def _kill_after(proc: subprocess.Popen[bytes], done: Path, shards: int, limit: float) -> int:
    """SIGKILL `proc` once `shards` shards are committed; returns how many were."""
    end = time.monotonic() + limit
    while time.monotonic() < end and proc.poll() is None:
        if done.is_dir() and len(list(done.glob("*.json"))) >= shards:
            break
        time.sleep(0.005)
    assert proc.poll() is None, f"worker ended early: {proc.stderr.read().decode()[-2000:]}"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    return len(list(done.glob("*.json")))


def test_resume_after_kill_is_bitwise_identical(tmp_path) -> None:
    sys.path.insert(0, str(HERE))
    import features_store_worker as worker

    ds = worker.slow_dataset(0.0)
    enc = worker.encoder()
    root = store_dir(tmp_path / "killed", ds, enc)
    # Killed twice (after 2 and after 6 commits; the kill lands wherever the run is),
    # then finished by a third run.
    proc = _run_worker(tmp_path / "killed", 0.05)
    first = _kill_after(proc, root / "done", 2, 120)
    assert not (root / "meta.json").exists() and (root / "vectors.npy.partial").exists()
    proc = _run_worker(tmp_path / "killed", 0.05)
    second = _kill_after(proc, root / "done", first + 4, 120)
    assert first >= 2 and second >= first + 4 and not (root / "meta.json").exists()
    plan = json.loads((root / "plan.json").read_text())
    assert second < plan["n_rows"] // plan["shard_rows"]  # killed before the end
    resumed = embed_dataset(
        ds,
        enc,
        tmp_path / "killed",
        batch_size=worker.BATCH_SIZE,
        shard_rows=worker.SHARD_ROWS,
        progress=False,
    )
    clean = embed_dataset(
        ds,
        enc,
        tmp_path / "clean",
        batch_size=worker.BATCH_SIZE,
        shard_rows=worker.SHARD_ROWS,
        progress=False,
    )
    assert resumed.vectors.shape == clean.vectors.shape == (64, 1280)
    assert resumed.vectors.tobytes() == clean.vectors.tobytes()  # bitwise


def test_layout_change_restarts_and_batch_size_is_pinned(tmp_path, visual) -> None:
    ds = make_dataset(2, t=6)
    root = store_dir(tmp_path, ds, visual)
    clean = embed_dataset(ds, visual, tmp_path / "ref", batch_size=3, shard_rows=4, progress=False)
    embed_dataset(ds, visual, tmp_path, batch_size=3, shard_rows=4, progress=False)
    # Pretend the run died before finishing: drop the completion mark and one commit.
    meta = root / "meta.json"
    meta.unlink()
    (root / "vectors.npy").rename(root / "vectors.npy.partial")
    (root / "done").mkdir()
    for s in range(3):
        if s != 1:
            (root / "done" / f"{s:06d}.json").write_text("{}")
    # A different --batch-size on resume keeps the one the run started with.
    again = embed_dataset(ds, visual, tmp_path, batch_size=7, shard_rows=4, progress=False)
    assert again.vectors.tobytes() == clean.vectors.tobytes()
    assert read_meta(root)["batch_size"] == 3
    # Killed between the final rename and the metadata: finished without recomputing.
    meta.unlink()
    (root / "done").mkdir()
    for s in range(4):
        (root / "done" / f"{s:06d}.json").write_text("{}")
    mtime = (root / "vectors.npy").stat().st_mtime_ns
    embed_dataset(ds, visual, tmp_path, batch_size=3, shard_rows=4, progress=False)
    assert (root / "vectors.npy").stat().st_mtime_ns == mtime and meta.is_file()
    assert not (root / "done").exists()
    # A different shard size is a different layout: the folder starts afresh.
    meta.unlink()
    fresh = embed_dataset(ds, visual, tmp_path, batch_size=3, shard_rows=5, progress=False)
    np.testing.assert_allclose(fresh.vectors, clean.vectors, atol=1e-5)
    assert read_meta(root)["shard_rows"] == 5


def test_cli_embed_real_robomimic(tmp_path) -> None:
    from collage.cli import main

    data = HERE.parents[1] / "shared" / "data" / "robomimic_lift" / "test.hdf5"
    if not data.is_file():
        pytest.skip(f"real test data absent: {data}")
    code = main(
        [
            "embed",
            str(data),
            "--modality",
            "visual",
            "--set",
            "image_size=32",
            "--embed-camera",
            "agentview",
            "--cache",
            str(tmp_path),
            "--quiet",
        ]
    )
    assert code == 0
    (folder,) = [p for p in tmp_path.iterdir() if p.name.startswith("efficientnet-lite0")]
    meta = read_meta(folder)
    assert meta["n_rows"] > 400 and meta["dim"] == 1280 and meta["cameras"] == ["agentview"]
    vec = np.load(folder / "vectors.npy")
    assert np.isfinite(vec).all() and vec.std() > 0
    code = main(
        [
            "embed",
            str(data),
            "--modality",
            "br",
            "--set",
            "hidden=16",
            "--set",
            "latent_dim=8",
            "--epochs",
            "1",
            "--cache",
            str(tmp_path),
            "--model",
            str(tmp_path / "br.pt"),
            "--quiet",
        ]
    )
    assert code == 0 and (tmp_path / "br.pt").is_file()
    assert len(list((tmp_path / "models").glob("br-vae-*.pt"))) == 1


def test_cli_user_errors(tmp_path, capsys) -> None:
    from collage.cli import main

    assert (
        main(
            [
                "embed",
                str(tmp_path),
                "--modality",
                "visual",
                "--encoder",
                "clip",
                "--cache",
                str(tmp_path),
            ]
        )
        == 2
    )
    assert "--encoder: 'clip' is not a visual encoder" in capsys.readouterr().err
    assert (
        main(
            [
                "embed",
                str(tmp_path),
                "--modality",
                "visual",
                "--set",
                "oops",
                "--cache",
                str(tmp_path),
            ]
        )
        == 2
    )
    assert main(["encoders"]) == 0
    assert "efficientnet-lite0" in capsys.readouterr().out


def test_bad_camera_or_cache_place_leaves_no_store_folder(tmp_path, visual) -> None:
    cache = tmp_path / "cache"
    ds = Dataset([make_episode(0, t=3, cameras=2), make_episode(1, t=3, cameras=1)])
    with pytest.raises(UserError, match="--embed-camera top"):  # not in any episode
        embed_dataset(ds, visual, cache, cameras=["top"], progress=False)
    assert not cache.exists()
    with pytest.raises(UserError, match="--embed-camera cam1"):  # only in the first episode
        embed_dataset(ds, visual, cache, cameras=["cam1"], progress=False)
    assert list(cache.iterdir()) == []  # the store folder, with no shard committed, is gone
    blocker = tmp_path / "afile"
    blocker.write_text("x")
    with pytest.raises(UserError, match="afile is a file, not a folder"):
        embed_dataset(ds, visual, blocker / "cache", progress=False)


def test_cli_embed_bad_option_type_and_model_file(tmp_path, capsys) -> None:
    from collage.cli import main

    data = tmp_path / "d.hdf5"
    from collage.data import write_robomimic

    write_robomimic(data, list(make_dataset(1)))
    bad_model = tmp_path / "model.pt"
    bad_model.write_text("not a checkpoint")
    blocker = tmp_path / "afile"
    blocker.write_text("x")
    cases = [
        (
            ["--modality", "visual", "--set", "image_size=abc"],
            "--set image_size: expected an integer",
        ),
        (["--modality", "language", "--set", "model=3"], "--set model: expected a string"),
        (["--modality", "br", "--model", str(bad_model)], "not a readable model file"),
        (["--modality", "br", "--model", str(blocker / "m.pt")], "afile is a file"),
        (["--modality", "br", "--cache", str(blocker / "c")], "afile is a file"),
    ]
    for extra, message in cases:
        argv = ["embed", str(data), "--cache", str(tmp_path / "cache"), "--quiet", *extra]
        if "--cache" in extra:
            argv[2:4] = []
        assert main(argv) == 2, extra
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and message in err and "Traceback" not in err, err
    assert not (tmp_path / "cache").exists()


def test_cli_embed_checks_cameras_and_needs_before_any_work(tmp_path, capsys) -> None:
    # A shape embedding of data without depth fitted the shape model first (progress lines)
    # and failed after; a misspelt --embed-camera was blamed on --camera (a reader flag).
    from collage.cli import main
    from collage.data import write_robomimic
    from test_data_robomimic import make_episode as rgb_episode

    data = tmp_path / "rgb.hdf5"
    write_robomimic(data, [rgb_episode(i, t=4, rich=False) for i in range(2)])
    cases = [
        (
            ["--modality", "shape"],
            "--modality shape: needs a camera with depth, segmentation masks and intrinsics; "
            f"{data}: episode ep0 has none (cameras: agentview: rgb)",
        ),
        (
            ["--modality", "visual", "--embed-camera", "nope"],
            f"--embed-camera nope: {data}: episode ep0 has no such camera (has: agentview)",
        ),
        (
            ["--modality", "shape", "--prior", str(data), "--embed-camera", "agentview"],
            "--modality shape: needs a camera with depth",
        ),
    ]
    for extra, message in cases:
        argv = ["embed", str(data), "--cache", str(tmp_path / "cache"), *extra]
        assert main(argv) == 2, extra
        out, err = capsys.readouterr()
        assert out == "" and err.count("\n") == 1 and message in err, err
    assert not (tmp_path / "cache").exists()  # no model fitted, no store begun


def test_the_device_names_its_own_folder_and_is_recorded(
    tmp_path, visual, monkeypatch, capsys
) -> None:
    import copy

    import torch

    ds = make_dataset(2, t=4)
    embed_dataset(ds, visual, tmp_path, progress=False)
    root = store_dir(tmp_path, ds, visual)
    assert read_meta(root)["device"] == "cpu"
    gpu = copy.copy(visual)
    gpu.device = "cuda:1"  # naming only: nothing runs on it here
    other = store_dir(tmp_path, ds, gpu)
    assert other != root and other.name.startswith("efficientnet-lite0-")
    gpu.device = "cuda"  # the index does not change the floats: the same folder
    assert store_dir(tmp_path, ds, gpu) == other
    # `collage embed --device` is checked before anything is read or made.
    from collage.cli import main

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert (
        main(
            [
                "embed",
                str(tmp_path / "nothing"),
                "--modality",
                "visual",
                "--device",
                "cuda",
                "--cache",
                str(tmp_path / "new"),
            ]
        )
        == 2
    )
    err = capsys.readouterr().err
    assert "--device: 'cuda' but no CUDA device is visible here" in err
    assert not (tmp_path / "new").exists()
