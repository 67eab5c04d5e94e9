"""RGB frames as every consumer expects them: uint8 [.., H, W, 3].

The one rule for a stored frame dtype other than uint8: float frames in [0, 1] are
scaled by 255 (one warning per camera), anything else is refused in one line naming the
camera and dtype, never cast (an int16 frame wrapped modulo 256, a [0, 1] float frame
turned black). It is applied where frames can arrive in another dtype: the HDF5
reader's RGB streams (the embedding path, the policy and `collage convert` all read
those) and `write_robomimic` for in-memory episodes. The LeRobot and RLDS readers decode
video, PNG or JPEG, which are uint8 by construction.
"""

from __future__ import annotations

import logging

import numpy as np

from collage.errors import UserError

log = logging.getLogger("collage.data")
_warned: set[str] = set()


def _refuse(dtype: np.dtype, where: str, why: str) -> UserError:
    return UserError(
        f"{where}: RGB frames are {np.dtype(dtype).name}{why}; expected uint8 (0..255) or "
        "float in [0, 1]; convert the frames, or leave the camera out (--camera)"
    )


def check_rgb_dtype(dtype: np.dtype | type, where: str) -> None:
    """Refuse a frame dtype that can never be read as RGB (integers other than uint8,
    bool, strings): known from the dtype alone, so readers call it when they open."""
    dt = np.dtype(dtype)
    if dt != np.uint8 and dt.kind != "f":
        raise _refuse(dt, where, "")


def to_uint8(frames: np.ndarray, where: str, camera: str) -> np.ndarray:
    """`frames` as uint8: unchanged when uint8, ×255 (rounded) when float in [0, 1]
    (warned once per camera and dtype in a process, not once per episode)."""
    frames = np.asarray(frames)
    if frames.dtype == np.uint8:
        return frames
    check_rgb_dtype(frames.dtype, where)
    if frames.size == 0:
        return frames.astype(np.uint8)
    lo, hi = float(np.min(frames)), float(np.max(frames))
    if not (np.isfinite(lo) and np.isfinite(hi)) or lo < 0.0 or hi > 1.0:
        raise _refuse(frames.dtype, where, f" with values in [{lo:g}, {hi:g}], not [0, 1]")
    key = f"{camera}:{frames.dtype.name}"
    if key not in _warned:
        _warned.add(key)
        log.warning(
            "%s: RGB frames are %s in [0, 1]; scaled ×255 to uint8 (every episode's %r frames)",
            where,
            frames.dtype.name,
            camera,
        )
    return np.rint(frames * 255.0).astype(np.uint8)


def resize_frames(frames: np.ndarray, size: int) -> np.ndarray:
    """The policy's resize (training, rollouts and lean retrieved sets read the same pixels):
    uint8 [N, H, W, 3] → [N, size, size, 3] (area interpolation); no-op when size is 0."""
    if size == 0 or frames.shape[1:3] == (size, size):
        return np.ascontiguousarray(frames)
    import cv2

    out = np.empty((frames.shape[0], size, size, 3), np.uint8)
    for i, f in enumerate(frames):
        out[i] = cv2.resize(f, (size, size), interpolation=cv2.INTER_AREA)
    return out
