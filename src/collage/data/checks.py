"""The one check for non-finite numbers in what a stage reads.

Readers call `check_finite` on every float array they hand out (actions, end-effector
positions, low-dim observations, simulator `states`, rewards, depth and float-stored
images); integer pixels cannot hold NaN and are not scanned. A NaN or infinity stops
the run with one line naming the file, the episode, the key and the first bad index,
instead of turning into all-NaN embeddings, a `loss=nan` policy or `NaN` tokens in a JSON file.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from collage.errors import UserError

FLOAT32_MAX = float(np.finfo(np.float32).max)


def first_non_finite(arr: Any, *, float32: bool = False) -> tuple[int, ...] | None:
    """Index of the first NaN/inf in `arr` (None if all finite or not a float array);
    `float32`: also the first value too large for float32 (it would become inf)."""
    a = np.asarray(arr)
    if a.dtype.kind not in "fc" or a.size == 0:
        return None
    bad = ~np.isfinite(a)
    if float32 and a.dtype.itemsize > (8 if a.dtype.kind == "c" else 4):
        with np.errstate(invalid="ignore"):
            bad |= np.abs(a) > FLOAT32_MAX
    if not bad.any():
        return None
    return tuple(int(i) for i in np.unravel_index(int(np.argmax(bad)), a.shape))


def check_finite(
    arr: Any, *, file: str, episode: str, key: str, times: Any = None, float32: bool = True
) -> None:
    """Raise a one-line `UserError` if the float array `arr` holds NaN or infinity, or
    (`float32`, the default: readers hand out float32) a value beyond float32's range.

    `times` maps the first axis to time indices, for arrays that hold some frames of a
    longer stream (a camera's frames 10, 20, 30: `times=[10, 20, 30]`).
    """
    index = first_non_finite(arr, float32=float32)
    if index is None:
        return
    value = np.asarray(arr)[index]
    shown = index
    if times is not None and index:
        shown = (int(np.asarray(times).reshape(-1)[index[0]]), *index[1:])
    at = ", ".join(str(i) for i in shown)
    where = f"{file}: episode {episode}: {key} is {value} at index [{at}]"
    if np.isfinite(value):
        raise UserError(
            f"{where}, outside float32's range (±{FLOAT32_MAX:.7g}), which the data is "
            "read as; fix or drop this episode"
        )
    raise UserError(f"{where} (non-finite numbers cannot be used; fix or drop this episode)")


def actions_digest(ep: Any) -> str:
    """A demonstration's identity for copy checks: its actions, bit for bit, and their
    shape (the same actions are the same demonstration)."""
    import hashlib

    actions = np.ascontiguousarray(np.asarray(ep.actions, dtype=np.float32))
    return hashlib.blake2b(actions.tobytes(), digest_size=16).hexdigest() + str(actions.shape)
