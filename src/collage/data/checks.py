"""The one check for non-finite numbers in what a stage reads.

Readers call `check_finite` on every float array they hand out (actions, end-effector
positions, low-dim states, rewards, depth and float-stored images); integer pixels cannot
hold NaN and are not scanned. A NaN or infinity stops the run with one line naming the
file, the episode, the key and the first bad index, instead of turning into all-NaN
embeddings, a `loss=nan` policy or `NaN` tokens in a JSON file.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from collage.errors import UserError


def first_non_finite(arr: Any) -> tuple[int, ...] | None:
    """Index of the first NaN/inf in `arr` (None if all finite or not a float array)."""
    a = np.asarray(arr)
    if a.dtype.kind not in "fc" or a.size == 0:
        return None
    bad = ~np.isfinite(a)
    if not bad.any():
        return None
    return tuple(int(i) for i in np.unravel_index(int(np.argmax(bad)), a.shape))


def check_finite(
    arr: Any, *, file: str, episode: str, key: str, times: Any = None
) -> None:
    """Raise a one-line `UserError` if the float array `arr` holds NaN or infinity.

    `times` maps the first axis to time indices, for arrays that hold some frames of a
    longer stream (a camera's frames 10, 20, 30: `times=[10, 20, 30]`).
    """
    index = first_non_finite(arr)
    if index is None:
        return
    value = np.asarray(arr)[index]
    shown = index
    if times is not None and index:
        shown = (int(np.asarray(times).reshape(-1)[index[0]]), *index[1:])
    at = ", ".join(str(i) for i in shown)
    raise UserError(
        f"{file}: episode {episode}: {key} is {value} at index [{at}] (non-finite numbers "
        "cannot be used; fix or drop this episode)"
    )


def actions_digest(ep: Any) -> str:
    """A demonstration's identity for copy checks: its actions, bit for bit, and their
    shape (the same actions are the same demonstration)."""
    import hashlib

    actions = np.ascontiguousarray(np.asarray(ep.actions, dtype=np.float32))
    return hashlib.blake2b(actions.tobytes(), digest_size=16).hexdigest() + str(actions.shape)
