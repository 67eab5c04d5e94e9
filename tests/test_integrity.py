"""Issue 21, item 1: nothing corrupt is served. A lookup re-hashes small files and any file
whose mtime moved since commit; a missing checksums.json is damage; entries committed
before mtimes were recorded stay readable."""

from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path

import numpy as np
import pytest

from collage import cache_verify, integrity
from collage.cli import main
from collage.errors import UserError
from collage.experiment.store import StageStore
from collage.features import embed_dataset, load_embeddings, store_dir
from features_helpers import make_dataset, one_torch_thread


@pytest.fixture(autouse=True, scope="module")
def _one_thread():  # type: ignore[no-untyped-def]
    yield from one_torch_thread()


@pytest.fixture(scope="module")
def visual():  # type: ignore[no-untyped-def]
    from collage.features import get_encoder

    return get_encoder("visual", image_size=32)


@pytest.fixture
def only_mtimes(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every file counts as large: only a moved mtime makes a lookup re-hash it (the
    vectors of these tests are small; real ones are gigabytes)."""
    monkeypatch.setattr(integrity, "SMALL_BYTES", -1)


def _flip_byte(path: Path, back: int = 3) -> None:
    with open(path, "r+b") as f:
        f.seek(path.stat().st_size - back)
        byte = f.read(1)
        f.seek(-1, 1)
        f.write(bytes([byte[0] ^ 0x40]))


def _touch_later(path: Path) -> None:
    """Some file systems keep coarse mtimes: make sure an edit moves it."""
    st = path.stat()
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))


def test_manifest_records_mtimes(tmp_path: Path, visual) -> None:  # type: ignore[no-untyped-def]
    ds = make_dataset(1, t=3)
    embed_dataset(ds, visual, tmp_path, progress=False)
    root = store_dir(tmp_path, ds, visual)
    files = json.loads((root / "checksums.json").read_text())["files"]
    assert files["vectors.npy"]["mtime_ns"] == (root / "vectors.npy").stat().st_mtime_ns
    # The completion mark is written after its manifest: no mtime, hashed (it is small).
    assert "mtime_ns" not in files["meta.json"]


def test_flipped_bytes_in_vectors_are_not_reused_by_embed(
    tmp_path: Path,
    visual,
    only_mtimes: None,  # type: ignore[no-untyped-def]
    caplog: pytest.LogCaptureFixture,
) -> None:
    ds = make_dataset(2, t=5)
    clean = np.array(embed_dataset(ds, visual, tmp_path, progress=False).vectors)
    vectors = store_dir(tmp_path, ds, visual) / "vectors.npy"
    _flip_byte(vectors)
    _touch_later(vectors)
    with pytest.raises(
        UserError,
        match=r"damaged embedding store entry: vectors\.npy does "
        r"not match its checksum",
    ) as err:
        load_embeddings(vectors.parent)
    assert "\n" not in str(err.value)
    with caplog.at_level(logging.WARNING):
        again = embed_dataset(ds, visual, tmp_path, progress=False)
    assert "damaged" in caplog.text and "rebuilding" in caplog.text
    np.testing.assert_array_equal(again.vectors, clean)


def test_what_a_lookup_does_not_see_verify_does(
    tmp_path: Path,
    visual,
    only_mtimes: None,  # type: ignore[no-untyped-def]
    capsys: pytest.CaptureFixture[str],
) -> None:
    """The documented limit: a same-size edit of a large file that restores its mtime."""
    ds = make_dataset(1, t=4)
    embed_dataset(ds, visual, tmp_path, progress=False)
    vectors = store_dir(tmp_path, ds, visual) / "vectors.npy"
    st = vectors.stat()
    _flip_byte(vectors)
    os.utime(vectors, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert load_embeddings(vectors.parent) is not None
    assert main(["cache", "verify", str(tmp_path), "--quick"]) == 0
    assert main(["cache", "verify", str(tmp_path)]) == 1
    assert "vectors.npy does not match its checksum" in capsys.readouterr().out


def _build(store: StageStore, kind: str, key: str, write) -> Path:  # type: ignore[no-untyped-def]
    return store.build(kind, key, write, {"kind": kind}, cpu_clock=time.process_time).path


def test_a_one_digit_edit_of_cached_weights_is_rebuilt(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    store = StageStore(tmp_path)
    calls = []

    def weigh(work: Path) -> None:
        calls.append(1)
        (work / "weights.json").write_text(json.dumps({"weights": [0.25, 0.75]}))

    entry = _build(store, "weigh", "k1", weigh)
    doc = (entry / "weights.json").read_text()
    (entry / "weights.json").write_text(doc.replace("0.75", "0.25"))  # sums to 0.5
    _touch_later(entry / "weights.json")
    with caplog.at_level(logging.WARNING):
        assert store.lookup("weigh", "k1") is None
    assert "weights.json does not match its checksum" in caplog.text
    assert list(tmp_path.glob("weigh/.k1.damaged-*"))
    again = _build(store, "weigh", "k1", weigh)
    assert json.loads((again / "weights.json").read_text())["weights"] == [0.25, 0.75]
    assert len(calls) == 2
    # Small files are hashed whatever their mtime says: an edit that restores it too.
    st = (again / "weights.json").stat()
    (again / "weights.json").write_text(doc.replace("0.25", "0.75"))
    os.utime(again / "weights.json", ns=(st.st_atime_ns, st.st_mtime_ns))
    assert store.lookup("weigh", "k1") is None


def test_a_priors_vectors_reversed_in_place_are_rebuilt(
    tmp_path: Path, visual, only_mtimes: None
) -> None:  # type: ignore[no-untyped-def]
    """An embed stage's folder holds an embedding store: both the stage lookup and the
    store's own open see rows reversed in place (same size, new mtime)."""
    store = StageStore(tmp_path / "cache")
    ds = make_dataset(3, t=4)

    def embed(work: Path) -> None:
        embed_dataset(ds, visual, work, progress=False)

    entry = _build(store, "embed", "prior", embed)
    inner = store_dir(entry, ds, visual)
    clean = np.array(load_embeddings(inner).vectors)
    rows = np.load(inner / "vectors.npy", mmap_mode="r+")
    rows[:] = rows[::-1].copy()
    rows.flush()
    del rows
    _touch_later(inner / "vectors.npy")
    with pytest.raises(UserError, match=r"vectors\.npy does not match its checksum"):
        load_embeddings(inner)
    assert store.lookup("embed", "prior") is None
    rebuilt = _build(store, "embed", "prior", embed)
    np.testing.assert_array_equal(load_embeddings(store_dir(rebuilt, ds, visual)).vectors, clean)


def test_entries_committed_without_mtimes_stay_readable(
    tmp_path: Path, visual, only_mtimes: None
) -> None:  # type: ignore[no-untyped-def]
    ds = make_dataset(1, t=4)
    embed_dataset(ds, visual, tmp_path, progress=False)
    root = store_dir(tmp_path, ds, visual)
    manifest = root / "checksums.json"
    doc = json.loads(manifest.read_text())
    for entry in doc["files"].values():
        entry.pop("mtime_ns", None)
    manifest.write_text(json.dumps(doc))  # as written before mtimes were recorded
    _touch_later(root / "vectors.npy")
    assert load_embeddings(root) is not None
    assert cache_verify.verify_tree(tmp_path) == ([root], [])


def test_a_missing_manifest_is_damage(
    tmp_path: Path,
    visual,  # type: ignore[no-untyped-def]
    capsys: pytest.CaptureFixture[str],
    caplog: pytest.LogCaptureFixture,
) -> None:
    ds = make_dataset(1, t=4)
    clean = np.array(embed_dataset(ds, visual, tmp_path, progress=False).vectors)
    root = store_dir(tmp_path, ds, visual)
    (root / "checksums.json").unlink()
    with pytest.raises(UserError, match=r"checksums\.json is missing"):
        load_embeddings(root)
    assert main(["cache", "verify", str(tmp_path)]) == 1
    out = capsys.readouterr().out.splitlines()
    assert out == [f"damaged: {root}: checksums.json is missing", "1 entries, 1 damaged"]
    with caplog.at_level(logging.WARNING):
        again = embed_dataset(ds, visual, tmp_path, progress=False)
    assert "checksums.json is missing" in caplog.text
    np.testing.assert_array_equal(again.vectors, clean)
    assert (root / "checksums.json").is_file()


def test_cache_verify_of_a_place_without_entries(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "empty" / "sub").mkdir(parents=True)
    assert main(["cache", "verify", str(tmp_path / "empty")]) == 2
    assert (
        capsys.readouterr().err.strip()
        == f"collage: error: no cache entries under {tmp_path / 'empty'}"
    )
