"""Pinhole calibration of a MuJoCo camera, in OpenCV conventions (shared by the simulators).

Intrinsics: from `cam_fovy` and the image size, pixel centres at integer coordinates.
Extrinsics: camera-to-world [4, 4] with OpenCV axes (x right, y down, z forward). Both
describe an image as it is stored; `collage.data.options.orient_intrinsics` carries the
intrinsics through a flip or rotation of the frames (the reader applies it).
"""

from __future__ import annotations

import numpy as np

# MuJoCo camera axes (x right, y up, looking along -z) to OpenCV (x right, y down, z fwd).
MJ_TO_CV = np.diag([1.0, -1.0, -1.0])
# New-image camera coordinates -> old ones for one np.rot90 (counter-clockwise) turn.
ROT90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def intrinsics(fovy_deg: float, height: int, width: int) -> np.ndarray:
    f = 0.5 * height / np.tan(np.radians(fovy_deg) / 2.0)
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def extrinsics(cam_xpos: np.ndarray, cam_xmat: np.ndarray, turns: int = 0) -> np.ndarray:
    """Camera-to-world [4, 4] in OpenCV axes for the image after `turns` rot90 turns."""
    rot = np.asarray(cam_xmat, dtype=np.float64).reshape(3, 3) @ MJ_TO_CV
    rot = rot @ np.linalg.matrix_power(ROT90, turns)
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = np.asarray(cam_xpos, dtype=np.float64)
    return out
