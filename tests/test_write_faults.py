"""Faults while writing (issue 11, items 9-11, 13, 14): a full disk, a damaged cache,
leftover temporaries, NaN on its way into JSON or a policy, and byte-reproducible outputs."""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import resource
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from collage.atomic import partial_prefix, save_torch, writer_tag
from collage.cli import main
from collage.data import Camera, Episode, Provenance, write_robomimic
from collage.errors import UserError
from features_helpers import make_dataset, one_torch_thread

HERE = Path(__file__).resolve().parent


@pytest.fixture(autouse=True, scope="module")
def _one_thread():  # type: ignore[no-untyped-def]
    yield from one_torch_thread()


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def noisy_episode(i: int, t: int = 40, size: int = 48) -> Episode:
    """Incompressible frames, so outputs are large next to a small disk."""
    rng = np.random.default_rng(i)
    steps = np.full((t - 1, 3), 0.01, np.float32)
    steps[t // 2] = 0.0
    return Episode(
        key=f"ep{i}",
        instruction=["open the door", "close it"][i % 2],
        actions=rng.normal(size=(t, 4)).astype(np.float32),
        ee_pos=np.concatenate([np.zeros((1, 3), np.float32), np.cumsum(steps, axis=0)]),
        low_dim={"state": rng.normal(size=(t, 5)).astype(np.float32)},
        cameras={"front": Camera(rgb=rng.integers(0, 255, (t, size, size, 3), np.uint8))},
        provenance=Provenance(source="synthetic", episode_key=f"ep{i}", task="door"),
    )


# --------------------------------------------------------------------- full disk


def _can_mount_tmpfs(path: Path) -> bool:
    if os.geteuid() != 0:
        return False
    path.mkdir(parents=True, exist_ok=True)
    probe = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(path)], capture_output=True
    )
    if probe.returncode != 0:
        return False
    subprocess.run(["umount", str(path)], check=True)
    return True


@contextlib.contextmanager
def small_disk(path: Path, size: int) -> Iterator[dict]:
    """A folder that holds at most `size` bytes: a tmpfs where this test may mount one
    (ENOSPC), else the file size limit of the command's process (EFBIG), set in the child
    by `preexec`. Yields the subprocess keyword arguments to run a command under it."""
    if _can_mount_tmpfs(path):
        subprocess.run(
            ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], check=True
        )
        try:
            yield {}
        finally:
            subprocess.run(["umount", "-l", str(path)], check=False)
        return
    path.mkdir(parents=True, exist_ok=True)

    def limit() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (size, resource.RLIM_INFINITY))

    yield {"preexec_fn": limit}


def collage(args: list[str], **kw: object) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "COLLAGE_FINGERPRINT_CACHE": "off"}
    return subprocess.run(
        [sys.executable, "-m", "collage.cli", *args],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
        **kw,
    )  # type: ignore[call-overload]


def assert_one_line_disk_full(res: subprocess.CompletedProcess[str], path: Path) -> None:
    assert res.returncode == 2, (res.returncode, res.stderr[-2000:])  # not 139, not 1
    lines = [ln for ln in res.stderr.strip().splitlines() if not ln.startswith("WARNING")]
    assert len(lines) == 1 and "Traceback" not in res.stderr, res.stderr[-2000:]
    assert str(path) in lines[0]
    assert "no space left" in lines[0] or "file size limit" in lines[0], lines[0]


@pytest.fixture(scope="module")
def noisy(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("noisy")
    prior = write_robomimic(root / "prior.hdf5", [noisy_episode(i) for i in range(6)])
    target = write_robomimic(root / "target.hdf5", [noisy_episode(100)])
    return {"prior": prior, "target": target, "root": root}


def test_convert_to_a_full_disk(noisy: dict[str, Path], tmp_path: Path) -> None:
    disk = tmp_path / "disk"
    with small_disk(disk, 200_000) as kw:
        res = collage(
            ["convert", str(noisy["prior"]), str(disk / "out.hdf5"), "--to", "robomimic"], **kw
        )
        assert_one_line_disk_full(res, disk / "out.hdf5")
        assert list(disk.iterdir()) == []  # no output, no temporary


def test_retrieve_to_a_full_disk_commits_nothing(noisy: dict[str, Path], tmp_path: Path) -> None:
    disk = tmp_path / "disk"
    cache = tmp_path / "cache"
    args = [
        "retrieve",
        "--prior",
        str(noisy["prior"]),
        "--target",
        str(noisy["target"]),
        "--modality",
        "visual",
        "--set",
        "image_size=32",
        "--k",
        "4",
        "--cache",
        str(cache),
        "--out",
        str(disk / "matches.parquet"),
        "--retrieved",
        str(disk / "set.hdf5"),
        "--quiet",
    ]
    from collage.data import open_dataset
    from collage.features import embed_dataset, get_encoder

    visual = get_encoder("visual", image_size=32)
    for ds in (noisy["prior"], noisy["target"]):  # the cache is on another, roomy disk
        embed_dataset(open_dataset(ds), visual, cache, progress=False)
    with small_disk(disk, 120_000) as kw:
        res = collage(args, **kw)
        assert_one_line_disk_full(res, disk / "set.hdf5")
        # Never a complete-looking matches.parquet beside a failed retrieved set.
        assert list(disk.iterdir()) == []


def test_embed_to_a_full_disk(noisy: dict[str, Path], tmp_path: Path) -> None:
    disk = tmp_path / "disk"
    with small_disk(disk, 100_000) as kw:  # the vectors need 240 x 1280 x 4 bytes
        res = collage(
            [
                "embed",
                str(noisy["prior"]),
                "--modality",
                "visual",
                "--set",
                "image_size=32",
                "--cache",
                str(disk),
                "--quiet",
            ],
            **kw,
        )
        assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr[-2000:]
        assert "vectors.npy: cannot write" in res.stderr
        assert list(disk.iterdir()) == []  # found before any work: nothing left


def test_writers_turn_a_full_disk_into_one_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A fault-injecting writer for what writes through Python: JSON, checkpoints, and
    the CLI's last line of defence for any writer that does not name its file."""
    from collage.weighting import ReferenceResult, WeightsResult, write_weights

    def full(*_: object, **__: object) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    result = WeightsResult(
        ["a"], [1.0], [ReferenceResult("a", {1: -1.0}, -1.0, 3, 4, 1, 2.0)], 2.0, "mean", {}
    )
    monkeypatch.setattr(Path, "write_text", full)
    with pytest.raises(UserError, match="no space left on device"):
        write_weights(result, tmp_path / "weights.json")
    monkeypatch.setattr(Path, "write_bytes", full)
    with pytest.raises(UserError, match=r"policy\.pt: cannot write: no space left"):
        save_torch({"x": 1}, tmp_path / "policy.pt")
    monkeypatch.undo()
    assert list(tmp_path.iterdir()) == []

    def raw_writer(**_: object) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr("collage.features.list_encoders", raw_writer)
    assert main(["encoders"]) == 2


# ------------------------------------------------------------ damaged store cache


@pytest.fixture(scope="module")
def visual():  # type: ignore[no-untyped-def]
    from collage.features import get_encoder

    return get_encoder("visual", image_size=32)


def test_a_truncated_vectors_file_is_rebuilt_or_refused_with_one_line(
    tmp_path: Path, visual, caplog: pytest.LogCaptureFixture
) -> None:  # type: ignore[no-untyped-def]
    import logging

    from collage.features import embed_dataset, load_embeddings, store_dir

    ds = make_dataset(2, t=5)
    clean = np.array(embed_dataset(ds, visual, tmp_path, progress=False).vectors)
    root = store_dir(tmp_path, ds, visual)
    vectors = root / "vectors.npy"
    with open(vectors, "r+b") as f:
        f.truncate(vectors.stat().st_size - 100)
    with pytest.raises(
        UserError,
        match=r"damaged embedding store entry: vectors.npy has \d+ "
        r"bytes, expected \d+ \(truncated",
    ) as err:
        load_embeddings(root)
    assert "\n" not in str(err.value)
    with caplog.at_level(logging.WARNING):
        again = embed_dataset(ds, visual, tmp_path, progress=False)
    assert "damaged" in caplog.text and "rebuilding" in caplog.text
    np.testing.assert_array_equal(again.vectors, clean)
    (root / "meta.json").write_text('{"layout": "collage-embeddings/1", "n_rows": ')
    with pytest.raises(UserError, match=r"meta\.json is not readable JSON"):
        load_embeddings(root)
    np.testing.assert_array_equal(
        embed_dataset(ds, visual, tmp_path, progress=False).vectors, clean
    )


def test_cache_verify_finds_a_changed_byte(
    tmp_path: Path,
    visual,  # type: ignore[no-untyped-def]
    capsys: pytest.CaptureFixture[str],
) -> None:
    from collage.features import embed_dataset, store_dir

    ds = make_dataset(2, t=4)
    embed_dataset(ds, visual, tmp_path, progress=False)
    embed_dataset(make_dataset(1, t=3), visual, tmp_path, progress=False)
    assert main(["cache", "verify", str(tmp_path)]) == 0
    assert capsys.readouterr().out.strip() == "2 entries, 0 damaged"
    vectors = store_dir(tmp_path, ds, visual) / "vectors.npy"
    with open(vectors, "r+b") as f:  # same size: only the checksum can tell
        f.seek(vectors.stat().st_size - 3)
        byte = f.read(1)
        f.seek(-1, 1)
        f.write(bytes([byte[0] ^ 0x40]))
    for quick in ([], ["--quick"]):  # --quick too: the file's mtime moved
        assert main(["cache", "verify", str(tmp_path), *quick]) == 1
        out = capsys.readouterr().out.splitlines()
        assert (
            out[0] == f"damaged: {vectors.parent}: vectors.npy does not match its "
            "checksum (changed or corrupt)"
        )
        assert out[-1] == "2 entries, 1 damaged"


def test_verify_tree_takes_any_folder_with_a_manifest(tmp_path: Path) -> None:
    """How a stage-cache entry plugs in: write checksums.json before its completion mark."""
    from collage.cache_verify import verify_tree
    from collage.integrity import write_manifest

    entry = tmp_path / "cache" / "train" / "k1"
    entry.mkdir(parents=True)
    (entry / "policy.pt").write_bytes(b"weights")
    write_manifest(entry, ["policy.pt"], pending={"meta.json": b"{}"})
    (entry / "meta.json").write_bytes(b"{}")
    assert verify_tree(tmp_path / "cache") == ([entry], [])
    (entry / "policy.pt").write_bytes(b"weightz")
    _, problems = verify_tree(tmp_path / "cache")
    assert [p.what for p in problems] == [
        "policy.pt does not match its checksum (changed or corrupt)"
    ]


# --------------------------------------------------------------- leftovers, usage


def _dead_pid() -> int:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def test_partials_whose_writer_is_gone_are_removed(tmp_path: Path) -> None:
    src = write_robomimic(tmp_path / "src.hdf5", [noisy_episode(0, t=4, size=8)])
    out = tmp_path / "out"
    out.mkdir()
    host, boot, _ = writer_tag().split("_")
    dead = out / f".x.hdf5.{host}_{boot}_{_dead_pid()}.abc123.partial"  # kill -9 leftover
    alive = out / f"{partial_prefix('y.hdf5')}def456.partial"  # this process: still writing
    elsewhere = out / f".z.hdf5.otherhost_{boot}_{_dead_pid()}.ghi789.partial"
    legacy = out / ".w.hdf5.jkl012.partial"  # no writer recorded: never guessed at
    for p in (dead, alive, elsewhere, legacy):
        p.write_bytes(b"\x89HDF half")
    assert main(["convert", str(src), str(out / "x.hdf5"), "--to", "robomimic"]) == 0
    assert sorted(p.name for p in out.iterdir()) == sorted(
        ["x.hdf5", alive.name, elsewhere.name, legacy.name]
    )


def test_usage_errors_are_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    for argv, text in (
        (["convert", "a.hdf5"], "Missing argument 'DST'"),
        (["info", "x", "--bogus"], "No such option '--bogus'"),
        (["info", "x", "--image-orientation", "sideways"], "sideways"),
    ):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and text in err, err
        assert err.startswith(f"collage {argv[0]}: error: ") and "--help" in err


# ------------------------------------------------------------------ NaN, JSON


def test_json_never_holds_nan(tmp_path: Path) -> None:
    from collage.atomic import dumps_json, write_json
    from collage.weighting import ReferenceResult, WeightsResult, write_weights

    with pytest.raises(UserError, match=r"scores\.visual is not a finite number"):
        dumps_json({"scores": {"visual": float("nan")}})
    with pytest.raises(UserError, match=r"a\[1\] is not a finite number"):
        write_json(tmp_path / "x.json", {"a": [1.0, float("inf")]})
    ref = ReferenceResult("visual", {1: float("nan")}, float("nan"), 3, 4, 1, 2.0)
    with pytest.raises(UserError, match="not a finite number"):
        write_weights(
            WeightsResult(["visual"], [float("nan")], [ref], 2.0, "mean", {}),
            tmp_path / "weights.json",
        )
    assert list(tmp_path.iterdir()) == []


def test_training_stops_on_a_non_finite_loss_and_writes_no_policy(tmp_path: Path) -> None:
    from collage.data import Dataset
    from collage.policy.train import train_final
    from policy_synth import hash_text_encoder, reach_dataset
    from test_train import _run

    target = reach_dataset(2, seed=0, t=10)
    bad = reach_dataset(2, seed=1, t=8)
    bad[1].actions[3, 0] = np.nan  # an in-memory set no reader checked
    run = _run(str(tmp_path / "run"))
    with pytest.raises(UserError, match=r"training: loss is nan at step \d+"):
        train_final(
            run, target, [bad, Dataset(list(bad))], text_encoder=hash_text_encoder, progress=False
        )
    assert not (tmp_path / "run" / "policy.json").exists()


# --------------------------------------------------------- byte-reproducible outputs


def test_the_same_inputs_give_the_same_bytes(tmp_path: Path, noisy: dict[str, Path]) -> None:
    import torch

    from collage.weighting import ReferenceResult, WeightsResult, timings_path, write_weights

    a, b = tmp_path / "a.hdf5", tmp_path / "deeper" / "b.hdf5"
    assert main(["convert", str(noisy["prior"]), str(a), "--to", "robomimic"]) == 0
    assert main(["convert", str(noisy["prior"]), str(b), "--to", "robomimic"]) == 0
    assert sha256(a) == sha256(b)
    # Checkpoints: torch names the records in its zip after the file it writes.
    obj = {"w": torch.arange(6.0), "step": 3}
    save_torch(obj, tmp_path / "one.pt")
    save_torch(obj, tmp_path / "two.pt")
    assert sha256(tmp_path / "one.pt") == sha256(tmp_path / "two.pt")
    torch.save(obj, tmp_path / "three.pt")
    torch.save(obj, tmp_path / "four.pt")
    assert sha256(tmp_path / "three.pt") != sha256(tmp_path / "four.pt")  # the old way
    # Weights: the same result took another number of seconds.
    for name, seconds in (("w1.json", 1.5), ("w2.json", 99.0)):
        ref = ReferenceResult("visual", {1: -1.25}, -1.25, 3, 4, 1, seconds)
        write_weights(
            WeightsResult(["visual"], [1.0], [ref], 2.0, "mean", {"k": 1}), tmp_path / name
        )
    assert sha256(tmp_path / "w1.json") == sha256(tmp_path / "w2.json")
    assert json.loads(timings_path(tmp_path / "w2.json").read_text()) == {
        "seconds": {"visual": 99.0}
    }


def test_a_trained_policy_is_byte_reproducible(tmp_path: Path) -> None:
    from collage.policy.train import train_final
    from policy_synth import hash_text_encoder, reach_dataset
    from test_train import _run

    target = reach_dataset(2, seed=0, t=10)
    retrieved = [reach_dataset(3, seed=1, t=8), reach_dataset(2, seed=2, t=9)]
    paths = [
        train_final(
            _run(str(tmp_path / name)),
            target,
            retrieved,
            text_encoder=hash_text_encoder,
            progress=False,
        )
        for name in ("first", "second")
    ]
    for name in ("model.safetensors", "policy.json"):
        assert sha256(paths[0] / name) == sha256(paths[1] / name)
    ckpts = [sorted((p / "checkpoints").glob("*.pt")) for p in paths]
    assert [sha256(c) for c in ckpts[0]] == [sha256(c) for c in ckpts[1]]


def test_a_file_size_limit_is_named_not_free_space(noisy: dict[str, Path], tmp_path: Path) -> None:
    """`ulimit -f` (EFBIG), set in the child whether or not a tmpfs could be mounted."""

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, resource.RLIM_INFINITY))

    out = tmp_path / "out.hdf5"
    res = collage(["convert", str(noisy["prior"]), str(out), "--to", "robomimic"], preexec_fn=limit)
    assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr[-2000:]
    lines = [ln for ln in res.stderr.strip().splitlines() if not ln.startswith("WARNING")]
    assert len(lines) == 1 and str(out) in lines[0], res.stderr
    assert (
        "the file size limit of this process was reached (195.3 KiB, `ulimit -f`)" in lines[0]
        and "free" not in lines[0]
    ), lines[0]
    assert list(tmp_path.iterdir()) == []


def test_signals_deferred_until_a_safe_point_then_the_previous_handler_runs() -> None:
    from collage.atomic import signals_deferred

    def exit_143(signum: int, frame: object) -> None:
        raise SystemExit(128 + signum)

    old_term = signal.signal(signal.SIGTERM, exit_143)
    old_int = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        with pytest.raises(SystemExit) as stopped, signals_deferred() as check:
            os.kill(os.getpid(), signal.SIGTERM)
            os.kill(os.getpid(), signal.SIGINT)  # ignored before: stays ignored
            reached = True  # the signal did not interrupt the block here
            check()
        assert reached and stopped.value.code == 143
        assert signal.getsignal(signal.SIGTERM) is exit_143
        with signals_deferred() as check:
            os.kill(os.getpid(), signal.SIGINT)
            check()  # nothing noted: returns
        signal.signal(signal.SIGINT, signal.default_int_handler)
        with pytest.raises(KeyboardInterrupt), signals_deferred():
            os.kill(os.getpid(), signal.SIGINT)  # noted; the block's end stops
    finally:
        signal.signal(signal.SIGTERM, old_term)
        signal.signal(signal.SIGINT, old_int)
