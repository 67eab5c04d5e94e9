"""Bounds on the sizes dataset metadata may declare, checked before anything is sized by them.

A feature spec (LeRobot `info.json`, TFDS `features.json`) says how large each step's
arrays and frames are; readers and writers shape arrays, progress and output files from
it. A typo or a hostile file (a shape of 44x100000x100000x3) must be one line, not an
allocation of terabytes or an overflow deep inside a writer.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from collage.errors import UserError

MAX_STEP_VALUES = 1 << 24  # values per step of one numeric feature (a 4096x4096 map)
MAX_FRAME_SIDE = 16384  # pixels: a frame's height or width (16K video)


def check_step_shape(shape: Sequence[int], where: str, key: str) -> None:
    """A numeric feature's per-step shape holds at most MAX_STEP_VALUES values."""
    n = math.prod(shape)
    if n > MAX_STEP_VALUES:
        raise UserError(
            f"{where}: feature {key} declares shape {list(shape)} ({n} values per step), "
            f"more than a dataset holds (at most {MAX_STEP_VALUES})"
        )


def check_frame(shape: Sequence[object], where: str, key: str) -> None:
    """A camera's frame (height, width, channels): positive integer sides up to
    MAX_FRAME_SIDE, 1, 3 or 4 channels."""
    ok = len(shape) == 3 and all(isinstance(v, int) and not isinstance(v, bool) for v in shape)
    if ok:
        h, w, c = (int(v) for v in shape)  # type: ignore[call-overload]
        ok = 0 < h <= MAX_FRAME_SIDE and 0 < w <= MAX_FRAME_SIDE and c in (1, 3, 4)
    if not ok:
        raise UserError(
            f"{where}: camera feature {key} declares frames of "
            f"{'x'.join(map(str, shape))}, not a frame size (height and width "
            f"1..{MAX_FRAME_SIDE}, 1, 3 or 4 channels)"
        )
