"""Sub-trajectory retrieval: velocity segmentation, exact S-DTW top-K, language and
per-state retrieval, matches tables and retrieved sets (docs/retrieval.md).

The engine knows arrays and episode offsets (`FrameEmbeddings`), not file formats.
Names are imported on first use, so light modules (the retrieval kinds registry, matches,
segmentation) load without the numba kernels.
"""

from __future__ import annotations

import importlib
from typing import Any

_WHERE = {
    "EngineOptions": "engine",
    "Hit": "engine",
    "search": "engine",
    "LanguageParams": "language",
    "retrieve_language": "language",
    "spread_budget": "language",
    "Match": "matches",
    "merge_shards": "matches",
    "read_matches": "matches",
    "split_k": "matches",
    "write_matches": "matches",
    "retrieve_states": "per_state",
    "Alignment": "sdtw",
    "SDTWParams": "sdtw",
    "sdtw_pair": "sdtw",
    "SegmentParams": "segment",
    "TargetSegment": "segment",
    "segment_bounds": "segment",
    "segment_episodes": "segment",
    "retrieve_subtrajectories": "subtraj",
}

__all__ = sorted(_WHERE)


def __getattr__(name: str) -> Any:
    if name not in _WHERE:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{_WHERE[name]}"), name)
