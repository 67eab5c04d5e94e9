"""Fingerprints cover exactly the streams a result reads, every byte of them, in the files
actually read (issue 11, item 1)."""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from collage.data import Dataset, open_dataset, write_robomimic
from collage.data import fingerprint as fpmod
from collage.errors import UserError
from collage.features import embed_dataset, get_encoder, store_dir
from features_helpers import make_dataset, one_torch_thread
from test_data_rlds import droid_episode, make_rlds


@pytest.fixture(autouse=True, scope="module")
def _one_thread():  # type: ignore[no-untyped-def]
    yield from one_torch_thread()


@pytest.fixture(autouse=True)
def _private_memo(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("COLLAGE_FINGERPRINT_CACHE", str(tmp_path / "memo.sqlite3"))
    fpmod.MEMO.clear()


def _file(path: Path, n: int = 3, t: int = 12) -> Path:
    return write_robomimic(path, list(make_dataset(n, t=t)))


def _age(path: Path, seconds: float = 3600) -> None:
    """Set mtime into the past: files this new are never remembered (racy)."""
    old = time.time() - seconds
    os.utime(path, (old, old))


def _black_out(path: Path, demo: str, frame: int) -> None:
    with h5py.File(path, "a") as f:
        ds = f[f"data/{demo}/obs/cam0_image"]
        ds[frame] = np.zeros(ds.shape[1:], ds.dtype)


def test_a_copy_edited_in_the_middle_gets_another_fingerprint_and_store(tmp_path: Path) -> None:
    visual = get_encoder("visual", image_size=32)
    clean = _file(tmp_path / "clean.hdf5", t=12)
    copy = tmp_path / "copy.hdf5"
    shutil.copy2(clean, copy)  # cp -p: same size, same mtime
    _black_out(copy, "demo_1", 7)  # not frame 0, n/2 or n-1 of any episode
    st = clean.stat()
    os.utime(copy, ns=(st.st_atime_ns, st.st_mtime_ns))
    a, b = open_dataset(clean), open_dataset(copy)
    assert a.fingerprint_of(["rgb"]) != b.fingerprint_of(["rgb"])
    assert store_dir(tmp_path / "c", a, visual) != store_dir(tmp_path / "c", b, visual)
    # What the edit did not touch keeps its fingerprint, so those vectors are reused.
    for streams in (["instruction"], ["actions", "ee_pos", "low_dim"], ["depth"]):
        assert a.fingerprint_of(streams) == b.fingerprint_of(streams), streams


def test_an_in_place_edit_with_its_mtime_put_back_is_seen(tmp_path: Path) -> None:
    path = _file(tmp_path / "d.hdf5")
    _age(path)
    before = open_dataset(path).fingerprint_of(["rgb"])
    st = path.stat()
    _black_out(path, "demo_2", 5)
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))  # `touch -r`: the size is the same too
    assert path.stat().st_size == st.st_size
    assert open_dataset(path).fingerprint_of(["rgb"]) != before


def test_stored_bytes_are_hashed_once_per_file_state(tmp_path: Path) -> None:
    path = _file(tmp_path / "m.hdf5", n=4, t=20)
    _age(path)
    start = fpmod.STATS["hashed_bytes"]
    first = open_dataset(path).fingerprint_of(["rgb", "depth"])
    hashed = fpmod.STATS["hashed_bytes"] - start
    assert hashed > 0
    fpmod.MEMO.clear()  # a new process: only the SQLite memo is left
    again = open_dataset(path).fingerprint_of(["rgb", "depth"])
    assert again == first and fpmod.STATS["hashed_bytes"] - start == hashed
    # A file written just now is not remembered: it may change within the clock's tick.
    fresh = _file(tmp_path / "fresh.hdf5", n=1)
    open_dataset(fresh).fingerprint_of(["rgb"])
    mid = fpmod.STATS["hashed_bytes"]
    open_dataset(fresh).fingerprint_of(["rgb"])
    assert fpmod.STATS["hashed_bytes"] > mid


def test_every_frame_counts_not_a_sample(tmp_path: Path) -> None:
    src = make_dataset(1, t=30)
    ep = src[0]
    changed = make_dataset(1, t=30)[0]
    rgb = np.asarray(changed.cameras["cam0"].rgb).copy()
    rgb[11, 3, 3] ^= 1  # one bit of one pixel of a frame the old sampling skipped
    changed.cameras["cam0"].rgb = rgb
    assert Dataset([ep]).fingerprint_of(["rgb"]) != Dataset([changed]).fingerprint_of(["rgb"])
    a = open_dataset(write_robomimic(tmp_path / "a.hdf5", [ep]))
    b = open_dataset(write_robomimic(tmp_path / "b.hdf5", [changed]))
    assert a.fingerprint_of(["rgb"]) != b.fingerprint_of(["rgb"])


def test_orientation_and_camera_choice_are_part_of_the_pixel_fingerprint(tmp_path: Path) -> None:
    path = write_robomimic(tmp_path / "two.hdf5", list(make_dataset(2, t=6, cameras=2)))
    ds = open_dataset(path)
    up = open_dataset(path, image_orientation="rotate-180")
    assert ds.fingerprint_of(["rgb"]) != up.fingerprint_of(["rgb"])
    assert ds.fingerprint_of(["instruction"]) == up.fingerprint_of(["instruction"])
    assert ds.fingerprint_of(["rgb"], ["cam0"]) != ds.fingerprint_of(["rgb"], ["cam1"])
    assert ds.fingerprint_of(["rgb"], ["cam0"]) == open_dataset(
        path, cameras=("cam0",)
    ).fingerprint_of(["rgb"])


def test_rlds_pixels_hash_their_record_bytes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import test_data_rlds

    a = open_dataset(make_rlds(tmp_path / "a", [droid_episode(i, 4) for i in range(3)]))
    eps = [droid_episode(i, 4) for i in range(3)]
    plain = test_data_rlds.frame
    monkeypatch.setattr(test_data_rlds, "frame", lambda v: plain(v) // 2)  # other pixels
    eps[1] = droid_episode(1, 4)  # the middle record: same numbers, other JPEG bytes
    b = open_dataset(make_rlds(tmp_path / "b", eps))
    assert a.fingerprint_of(["actions", "ee_pos"]) == b.fingerprint_of(["actions", "ee_pos"])
    ref = a[0].cameras["wrist_image_left"].rgb.stored
    assert ref.kind == "ranges" and len(ref.ranges) == 4
    assert a.fingerprint_of(["rgb"]) != b.fingerprint_of(["rgb"])


def test_a_broken_camera_breaks_nothing_else(tmp_path: Path) -> None:
    path = _file(tmp_path / "broken.hdf5")
    with h5py.File(path, "a") as f:  # garbage in the stored chunks of one camera stream
        ds = f["data/demo_1/obs/cam0_image"]
        offsets = []
        ds.id.chunk_iter(lambda c: offsets.append((c.byte_offset, c.size)))
    with open(path, "r+b") as raw:
        for off, size in offsets:
            raw.seek(off)
            raw.write(b"\xff" * size)
    ds = open_dataset(path)
    with pytest.raises(UserError, match="cam0_image"):
        np.asarray(ds[1].cameras["cam0"].rgb)  # decoding it fails, with one line
    ds.fingerprint_of(["rgb"])  # hashing stored bytes needs no decoding
    language = get_encoder("language")
    emb = embed_dataset(ds, language, tmp_path / "cache", progress=False)
    assert emb.vectors.shape == (3, 384)


def test_the_fingerprint_costs_far_less_than_reading_pixels(tmp_path: Path) -> None:
    # The cost is measured in benchmarks/bench_fingerprint.py; here only that it decodes
    # nothing: no frame loader runs.
    path = _file(tmp_path / "lazy.hdf5")
    ds = open_dataset(path)
    calls = []
    for i in range(len(ds)):
        ep = ds[i]
        stream = ep.cameras["cam0"].rgb
        loader = stream._loader

        def spy(index, _loader=loader):  # type: ignore[no-untyped-def]
            calls.append(index)
            return _loader(index)

        stream._loader = spy
        fpmod.episode_digest(ep, ["rgb"])
    assert calls == []
