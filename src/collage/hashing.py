"""`stable_hash`: the hex digest of a JSON value, for ids, cache keys and seeds."""

from __future__ import annotations

import hashlib
import json
from typing import Any


def stable_hash(obj: Any, *, size: int = 16) -> str:
    """Hex digest of a JSON-serialisable value (keys sorted), for ids and cache keys."""
    text = json.dumps(obj, sort_keys=True, default=str, separators=(",", ":"))
    return hashlib.blake2b(text.encode(), digest_size=size).hexdigest()
