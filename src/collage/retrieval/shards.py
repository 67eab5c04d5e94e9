"""Top-K over a prior split into several stores (shards): each shard searched on its own,
the partial lists merged into exactly the single-store answer.

Each (segment, episode) result depends on that pair alone, and the order (cost, episode
index, start) is total; so with global episode indices (a shard's local index plus the
episodes of the shards before it) the k best of the union of every shard's k best are the
k best of the whole prior, ties included: an episode in the global top-k is among the k
best of its own shard, since everything ahead of it there is ahead of it globally too.
The shards are searched one after another in this process (each a memory-mapped store
scanned in blocks), so memory is one shard's blocks at a time.
"""

from __future__ import annotations

import dataclasses
import heapq
import itertools
from collections.abc import Sequence

import numpy as np

from collage.retrieval.engine import EngineOptions, Hit, search
from collage.retrieval.sdtw import SDTWParams

Shard = tuple[np.ndarray, np.ndarray]  # (vectors [N, D], offsets [E + 1]) of one store


def search_shards(
    queries: Sequence[np.ndarray],
    shards: Sequence[Shard],
    k: int | Sequence[int],
    params: SDTWParams | None = None,
    options: EngineOptions | None = None,
) -> list[list[Hit]]:
    """`engine.search` over the concatenation of the shards' episodes, shard by shard.

    Episode indices in the hits are global: shard s's episode e is e plus the number of
    episodes in shards 0 … s − 1."""
    ks = [int(k)] * len(queries) if isinstance(k, int | np.integer) else [int(v) for v in k]
    parts: list[list[list[Hit]]] = []
    base = 0
    for vectors, offsets in shards:
        n_ep = len(offsets) - 1
        if n_ep > 0:
            found = search(queries, vectors, offsets, ks, params, options)
            parts.append(
                [[dataclasses.replace(h, episode=h.episode + base) for h in q] for q in found]
            )
        base += n_ep
    return merge_hits(parts, ks)


def merge_hits(parts: Sequence[Sequence[Sequence[Hit]]], ks: Sequence[int]) -> list[list[Hit]]:
    """Per query, the ks[q] smallest hits of every part (each part's list sorted)."""
    out = []
    for qi, k in enumerate(ks):
        merged = heapq.merge(*(part[qi] for part in parts))
        out.append(list(itertools.islice(merged, max(k, 0))))
    return out


def split_episodes(vectors: np.ndarray, offsets: np.ndarray, n_shards: int) -> list[Shard]:
    """The prior cut into n_shards consecutive episode ranges of about equal frames, each a
    view of its rows (a memory map stays one) with offsets from 0: what separate stores of
    those episodes hold."""
    offsets = np.asarray(offsets, dtype=np.int64)
    n_ep = len(offsets) - 1
    cuts = np.searchsorted(offsets, np.linspace(0, offsets[-1], n_shards + 1)[1:-1])
    edges = np.unique(np.concatenate([[0], np.clip(cuts, 0, n_ep), [n_ep]]))
    shards = []
    for e0, e1 in itertools.pairwise(edges):
        r0, r1 = int(offsets[e0]), int(offsets[e1])
        shards.append((vectors[r0:r1], offsets[e0 : e1 + 1] - r0))
    return shards
