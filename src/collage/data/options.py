"""Reader options shared by every format: key names, cameras, image orientation."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np

from collage.errors import UserError

Orientation = Literal["as-stored", "rotate-180", "flip-vertical"]
ORIENTATIONS: tuple[str, ...] = get_args(Orientation)


@dataclass(frozen=True)
class ReaderOptions:
    """How readers map a file's keys onto an `Episode`.

    Key names are matched relative to the format's observation namespace
    (HDF5 `obs/<name>`, RLDS `observation/<name>`, LeRobot `observation.<name>`).

    ee_pos_keys: candidates for a [T, 3] end-effector position; first present wins.
    state_keys: fallback when no ee_pos key exists: a state vector whose first three
        entries are the end-effector xyz (Bridge `state`, DROID `cartesian_position`,
        LeRobot `observation.state`).
    action_keys: candidates for the [T, A] action array.
    instruction_keys: candidates for the language instruction (RLDS step or
        episode_metadata features).
    cameras: camera names to load (None: all); naming an absent camera is an error.
    split: RLDS/TFDS only: read shards of this split (e.g. "train"); None reads all.
    verify_checksums: RLDS/TFDS only: check each TFRecord's crc32c while indexing.
    image_orientation: applied to every pixel stream on read. LIBERO stores frames
        upside down; pass "rotate-180" (or "flip-vertical") to see them upright.
        The default keeps frames as stored: nothing is ever flipped silently.
    """

    ee_pos_keys: tuple[str, ...] = ("ee_pos", "robot0_eef_pos", "eef_pos")
    state_keys: tuple[str, ...] = ("state", "cartesian_position")
    action_keys: tuple[str, ...] = ("actions", "action")
    instruction_keys: tuple[str, ...] = (
        "language_instruction", "natural_language_instruction", "instruction", "task"
    )
    cameras: tuple[str, ...] | None = None
    image_orientation: Orientation = "as-stored"
    split: str | None = None
    verify_checksums: bool = True

    def __post_init__(self) -> None:
        if self.image_orientation not in ORIENTATIONS:
            raise UserError(
                f"image_orientation: {self.image_orientation!r} is not one of "
                f"{', '.join(ORIENTATIONS)}"
            )
        for name in ("ee_pos_keys", "state_keys", "action_keys", "instruction_keys"):
            value = getattr(self, name)
            if isinstance(value, str):  # a bare string would be iterated per character
                object.__setattr__(self, name, (value,))
        if isinstance(self.cameras, str):
            object.__setattr__(self, "cameras", (self.cameras,))

    def wants_camera(self, name: str) -> bool:
        return self.cameras is None or name in self.cameras


def orient(frames: np.ndarray, orientation: str, *, single: bool) -> np.ndarray:
    """Apply `orientation` to frames [..., H, W(, C)]; `single` means no leading T axis."""
    if orientation == "as-stored":
        return frames
    h_axis = 0 if single else 1
    if orientation == "flip-vertical":
        return np.ascontiguousarray(np.flip(frames, axis=h_axis))
    return np.ascontiguousarray(np.flip(frames, axis=(h_axis, h_axis + 1)))


def orient_intrinsics(k: np.ndarray, orientation: str, height: int, width: int) -> np.ndarray:
    """Pinhole intrinsics [3, 3] of frames [height, width] after `orient(..., orientation)`.

    A flip mirrors pixel coordinates (v -> H-1-v, and u -> W-1-u for a rotation), so the
    focal lengths change sign with the axes they mirror; back-projected points are then
    the same whichever orientation the frames are read in.
    """
    k = np.asarray(k, dtype=np.float64)
    if orientation == "as-stored":
        return k
    flip = np.eye(3)
    flip[1, 1], flip[1, 2] = -1.0, height - 1.0
    if orientation == "rotate-180":
        flip[0, 0], flip[0, 2] = -1.0, width - 1.0
    return flip @ k
