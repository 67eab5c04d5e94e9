"""A sharded store: parts over episode ranges, joined into the unsharded store bit for bit,
and every way of joining the wrong parts refused in one line."""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from collage.data.episode import Dataset, Episode
from collage.errors import UserError
from collage.features import embed_dataset, get_encoder, load_embeddings, store_dir
from collage.features.base import Encoder
from collage.features.store import DamagedEntry, embed_part, join_parts, part_blocks
from features_helpers import make_dataset, one_torch_thread


@pytest.fixture(autouse=True, scope="module")
def _one_thread():  # type: ignore[no-untyped-def]
    yield from one_torch_thread()


@pytest.fixture(scope="module")
def visual():  # type: ignore[no-untyped-def]
    return get_encoder("visual", image_size=32)


@dataclass(frozen=True)
class _NoConfig:
    pass


class BatchSensitive(Encoder):
    """Vectors that depend on the batch they were computed in (as a GPU's or a threaded
    BLAS's may): what makes a store's batches part of its bits."""

    name, family, Config = "batch-sensitive", "visual", _NoConfig

    @property
    def dim(self) -> int:
        return 3

    def weights_hash(self) -> str:
        return "none"

    def prepare(self, episode: Episode, cameras, start: int, stop: int) -> np.ndarray:  # type: ignore[no-untyped-def]
        rgb = episode.cameras["cam0"].rgb[start:stop].astype(np.float32)
        return rgb.mean(axis=(1, 2))[:, None]  # [rows, 1 camera, 3]

    def forward(self, batch: np.ndarray) -> np.ndarray:
        return batch + batch.mean(axis=0, keepdims=True) * 1e-3 + len(batch)


def _ranges(n: int, per: int) -> list[tuple[int, int]]:
    return [(a, min(n, a + per)) for a in range(0, n, per)]


def _parts(ds: Dataset, enc, cache: Path, per: int, **kw) -> list[Path]:  # type: ignore[no-untyped-def]
    return [embed_part(ds, enc, cache, r, progress=False, **kw) for r in _ranges(len(ds), per)]


@pytest.mark.parametrize(
    ("per", "shard_rows", "cameras", "sensitive"),
    [(2, 4, 1, True), (1, 16, 1, True), (3, 5, 1, True), (2, 6, 2, False)],
)
def test_joined_parts_are_the_unsharded_store_byte_for_byte(
    tmp_path, visual, per, shard_rows, cameras, sensitive
) -> None:
    # Batches of 3 inputs cross episode boundaries inside a block, so a part that cut its
    # own batches at its episodes would give other floats (BatchSensitive makes that
    # visible on any machine); (1, 16): most parts begin no block and hold no rows.
    enc = BatchSensitive(_NoConfig()) if sensitive else visual
    ds = make_dataset(7, t=5, cameras=cameras)
    kw = {"batch_size": 3, "shard_rows": shard_rows}
    whole = embed_dataset(ds, enc, tmp_path / "whole", progress=False, **kw)
    parts = _parts(ds, enc, tmp_path / "parts", per, **kw)
    rows = [load_part_rows(p) for p in parts]
    assert sum(rows) == len(whole.vectors) and (per != 1 or 0 in rows)
    joined = join_parts(parts, tmp_path / "joined")
    ref = store_dir(tmp_path / "whole", ds, enc)
    assert joined.name == ref.name
    for name in ("vectors.npy", "meta.json"):
        assert (joined / name).read_bytes() == (ref / name).read_bytes(), name
    emb = load_embeddings(joined)
    assert emb is not None and emb.offsets.tolist() == whole.offsets.tolist()
    # Joining again finds the joined store; a part computed again is found, not redone.
    mtime = (joined / "vectors.npy").stat().st_mtime_ns
    assert join_parts(parts, tmp_path / "joined") == joined
    assert (joined / "vectors.npy").stat().st_mtime_ns == mtime
    assert embed_part(ds, enc, tmp_path / "parts", (0, per), progress=False, **kw) == parts[0]
    # A joined store damaged since is joined again, as embed_dataset rebuilds its own.
    vec = joined / "vectors.npy"
    data = bytearray(vec.read_bytes())
    data[-1] ^= 0xFF
    vec.write_bytes(data)
    assert join_parts(parts, tmp_path / "joined") == joined
    assert vec.read_bytes() == (ref / "vectors.npy").read_bytes()


def load_part_rows(part: Path) -> int:
    return int(np.load(part / "vectors.npy").shape[0])


def test_blocks_belong_to_the_part_their_first_row_lies_in() -> None:
    offsets = np.array([0, 5, 10, 15, 16, 30])
    assert part_blocks(offsets, 4, (0, 1)) == (0, 2)  # rows 0-4: blocks at 0 and 4
    assert part_blocks(offsets, 4, (1, 3)) == (2, 4)  # rows 5-14: blocks at 8 and 12
    assert part_blocks(offsets, 4, (3, 4)) == (4, 4)  # row 15: begins no block
    assert part_blocks(offsets, 4, (4, 5)) == (4, 8)  # rows 16-29, the last block short


def test_wrong_parts_are_refused_in_one_line(tmp_path, visual) -> None:
    ds = make_dataset(4, t=5)
    kw = {"batch_size": 3, "shard_rows": 4}
    parts = _parts(ds, visual, tmp_path / "parts", 2, **kw)
    out = tmp_path / "joined"
    with pytest.raises(UserError, match="a part is missing"):
        join_parts(parts[:1], out)
    with pytest.raises(UserError, match="do not follow the part before it"):
        join_parts(parts[::-1], out)
    other = _parts(make_dataset(4, t=5, seed0=10), visual, tmp_path / "other", 2, **kw)
    with pytest.raises(UserError, match="not a part of the same store"):
        join_parts([parts[0], other[1]], out)
    whole = store_dir(tmp_path / "w", ds, visual)
    embed_dataset(ds, visual, tmp_path / "w", progress=False, **kw)
    with pytest.raises(UserError, match="a whole store, not one part"):
        join_parts([whole], out)
    with pytest.raises(UserError, match="one part of a sharded store"):
        load_embeddings(parts[0])
    with pytest.raises(UserError, match="not a range of the dataset's 4 episodes"):
        embed_part(ds, visual, tmp_path / "parts", (2, 9), progress=False)
    # A part damaged after its commit is refused, never copied into the whole store.
    damaged = tmp_path / "damaged"
    shutil.copytree(parts[1].parent, damaged)
    vec = damaged / parts[1].name / "vectors.npy"
    data = bytearray(vec.read_bytes())
    data[-1] ^= 0xFF
    vec.write_bytes(data)
    with pytest.raises(DamagedEntry, match=r"vectors\.npy"):
        join_parts([parts[0], damaged / parts[1].name], out)
    assert not (out / whole.name / "meta.json").exists()
