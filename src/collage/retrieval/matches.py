"""Matches: the `Match` value, the parquet matches table, the K split and shard merging."""

from __future__ import annotations

import logging
import os
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path

from collage.atomic import atomic_file
from collage.errors import UserError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Match:
    """One retrieved span [start, end) of prior episode `episode_key` (index `episode_index`).

    target_episode / seg_start / seg_end: the target segment it answers (trajectory-level
    modalities use the whole target episode; per-state matches the target set, -1, -1).
    cost: the modality's score (S-DTW cost; 1 − cosine for language; distance for states),
    rank: 0-based within its target segment, in (cost, episode_index, start) order.
    """

    modality: str
    target_episode: str
    seg_start: int
    seg_end: int
    prior_dataset: str
    episode_key: str
    episode_index: int
    start: int
    end: int
    cost: float
    rank: int

    @property
    def length(self) -> int:
        return self.end - self.start

    @property
    def segment(self) -> tuple[str, str, int, int]:
        return (self.modality, self.target_episode, self.seg_start, self.seg_end)

    def sort_key(self) -> tuple[float, int, int]:
        return (self.cost, self.episode_index, self.start)


COLUMNS: tuple[str, ...] = tuple(f.name for f in fields(Match))


def split_k(k_total: int, n_segments: int, *, per_segment: bool = False) -> int:
    """Per-segment k from a per-modality total, as STRAP does: K // n (at least 1); with
    `per_segment`, `k_total` already counts per segment."""
    if k_total < 1:
        raise UserError(f"k: must be >= 1, got {k_total}")
    if per_segment:
        return k_total
    if n_segments < 1:
        raise UserError("target: no segments to retrieve for")
    k = k_total // n_segments
    if k == 0:
        log.warning(
            "k=%d is smaller than the %d target segments: retrieving 1 match per segment",
            k_total,
            n_segments,
        )
        k = 1
    return k


def merge_shards(parts: Iterable[Sequence[Match]], k: int) -> list[Match]:
    """Merge partial top-k lists from disjoint prior shards into the single-shard top-k.

    Exact because each (segment, episode) cost is independent of the other episodes and
    the order (cost, episode_index, start) is total; ranks are reassigned.
    """
    by_segment: dict[tuple[str, str, int, int], list[Match]] = {}
    for part in parts:
        for m in part:
            by_segment.setdefault(m.segment, []).append(m)
    out: list[Match] = []
    for seg in by_segment:
        best = sorted(by_segment[seg], key=Match.sort_key)[:k]
        out.extend(_with_rank(m, r) for r, m in enumerate(best))
    return out


def _with_rank(m: Match, rank: int) -> Match:
    d = asdict(m)
    d["rank"] = rank
    return Match(**d)


def write_matches(
    path: str | os.PathLike[str], matches: Sequence[Match], *, overwrite: bool = False
) -> Path:
    """Write the matches table (parquet, one row per match) atomically."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    schema = pa.schema(
        [
            ("modality", pa.string()),
            ("target_episode", pa.string()),
            ("seg_start", pa.int64()),
            ("seg_end", pa.int64()),
            ("prior_dataset", pa.string()),
            ("episode_key", pa.string()),
            ("episode_index", pa.int64()),
            ("start", pa.int64()),
            ("end", pa.int64()),
            ("cost", pa.float64()),
            ("rank", pa.int64()),
        ]
    )
    cols = {c: [getattr(m, c) for m in matches] for c in COLUMNS}
    table = pa.table(cols, schema=schema)
    path = Path(path)
    with atomic_file(path, overwrite=overwrite) as tmp:
        pq.write_table(table, tmp)
    return path


def read_matches(path: str | os.PathLike[str]) -> list[Match]:
    """Read a matches table written by `write_matches`."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: matches table not found")
    try:
        table = pq.read_table(path)
    except (pa.ArrowInvalid, OSError) as err:
        raise UserError(f"{path}: not a parquet matches table ({err})") from err
    missing = [c for c in COLUMNS if c not in table.column_names]
    if missing:
        raise UserError(f"{path}: matches table lacks column(s) {', '.join(missing)}")
    rows = table.select(list(COLUMNS)).to_pylist()
    return [Match(**row) for row in rows]
