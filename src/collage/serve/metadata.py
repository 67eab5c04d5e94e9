"""The metadata a server sends on connect: what the policy reads and returns, as plain data.

openpi's server sends a dict right after the handshake (`WebsocketClientPolicy
.get_server_metadata()` returns it); ours says what an observation must hold, the history
and chunk lengths, the instructions the policy was trained on, the request limits and the
collage version, merged over the policy's own `metadata` where it has one. Everything is
JSON-safe (no numpy), so a client can log or compare it as is.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import PurePath
from typing import Any

import numpy as np

from collage.policy.interface import collage_version
from collage.serve.observation import PROMPT_KEYS, RESET_KEY, ObservationSpec

PROTOCOL = "openpi-websocket"


def json_safe(value: Any) -> Any:
    """`value` with numpy values, tuples and paths as plain JSON types (others as str)."""
    if isinstance(value, Mapping):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple | set | frozenset):
        return [json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, np.generic):
        return json_safe(value.item())
    if isinstance(value, PurePath):
        return str(value)
    if value is None or isinstance(value, bool | int | float | str):
        return value
    return str(value)


def server_metadata(
    policy: Any, *, max_request_bytes: int, default_prompt: str | None
) -> dict[str, Any]:
    """The connect-time metadata for `policy` (a `CheckpointPolicy`)."""
    spec = policy.spec
    cfg = spec.model
    obs = ObservationSpec.of(policy)
    # What the policy is (its checkpoint's interface, `policy.metadata`, where it has one;
    # these figures otherwise) and what this server accepts (always the server's own).
    described: dict[str, Any] = {
        "collage_version": collage_version(),
        "obs_keys": list(cfg.obs_keys),
        "lowdim_dim": int(spec.lowdim_dim),
        "lowdim_widths": dict(obs.widths),
        "image_keys": [f"image/{c}" for c in policy.cameras],
        "image_size": int(cfg.image_size),
        "frame_stack": int(cfg.frame_stack),
        "action_chunk": int(cfg.action_chunk),
        "action_dim": int(spec.action_dim),
        "instructions": sorted(spec.instructions),
    }
    served: dict[str, Any] = {
        "server": "collage",
        "protocol": PROTOCOL,
        "default_prompt": default_prompt,
        "reset_key": RESET_KEY,
        "prompt_keys": list(PROMPT_KEYS),
        "max_request_bytes": int(max_request_bytes),
    }
    theirs = getattr(policy, "metadata", None)
    merged = json_safe(described)
    if isinstance(theirs, Mapping):
        merged.update(json_safe(theirs))
    merged.update(json_safe(served))
    return merged
