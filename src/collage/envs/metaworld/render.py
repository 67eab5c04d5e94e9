"""Render one fixed Meta-World camera: RGB, metric depth, a foreground mask, calibration.

Decisions (see docs/metaworld.md):
- Shadows off (`shadowsize = 0`, `offsamples = 0`) before any renderer exists: the
  default 4096² shadow map makes software rendering several times slower.
- One `mujoco.Renderer` per stream (RGB, depth, segmentation) rather than toggling one.
- Orientation: some of Meta-World's cameras are mounted rolled (`corner` is upside
  down). Every stream is rotated by the multiple of 90° that puts world +z closest to
  image up, and the extrinsics describe the rotated image, so frames and calibration
  always agree. `corner` gets 180°.
- Depth: MuJoCo's renderer linearises the depth buffer to meters along the optical axis
  (planar z-depth, not ray length); tests check it against `mj_ray`.
- Mask: 0 background (floor, table, walls, sky), 1 robot, 2 task objects; from geom ids.
- Intrinsics: pinhole from `cam_fovy` and image size, pixel centres at integer
  coordinates (OpenCV). Extrinsics: camera-to-world [4, 4], OpenCV axes (x right,
  y down, z forward).

Import this module only after `gl.configure_process` (it imports mujoco).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from collage.envs.calibration import extrinsics, intrinsics
from collage.envs.metaworld.cameras import check_camera
from collage.errors import UserError

# Bodies whose geoms are scenery; everything under "base" is the robot, the rest objects.
BACKGROUND_ROOTS = frozenset({"world", "tablelink", "RetainingWall"})
ROBOT_ROOTS = frozenset({"base"})
MASK_BACKGROUND, MASK_ROBOT, MASK_OBJECT = 0, 1, 2


def upright_turns(cam_xmat: np.ndarray) -> int:
    """Number of np.rot90 turns that bring world up nearest to image up."""
    r = np.asarray(cam_xmat, dtype=np.float64).reshape(3, 3)
    up_x, up_y = r[2, 0], r[2, 1]  # world z in camera x (right) and y (up)
    if np.hypot(up_x, up_y) < 1e-6:  # looking straight down or up: keep as mounted
        return 0
    angle = np.degrees(np.arctan2(up_y, up_x))  # 90 means already upright
    # One counter-clockwise turn moves image directions by +90 degrees.
    return int(np.round((90.0 - angle) / 90.0)) % 4


@dataclass
class Frame:
    rgb: np.ndarray  # [H, W, 3] uint8
    depth: np.ndarray | None  # [H, W] float32 meters
    mask: np.ndarray | None  # [H, W] uint8


class CameraRig:
    """Renderers for one fixed camera of one model; `close()` when done."""

    def __init__(
        self, model: Any, data: Any, camera: str, size: int, *, depth: bool, mask: bool
    ) -> None:
        self.camera = check_camera(camera)
        self.size = int(size)
        self._data = data
        model.vis.quality.shadowsize = 0
        model.vis.quality.offsamples = 0
        self.cam_id = int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera))
        if self.cam_id < 0:
            raise UserError(f"--camera: model has no camera {camera!r}")
        self._fovy = float(model.cam_fovy[self.cam_id])
        mujoco.mj_forward(model, data)  # camera poses are valid before the first step
        self.turns = upright_turns(data.cam_xmat[self.cam_id])
        self._rgb = mujoco.Renderer(model, self.size, self.size)
        self._depth: Any = None
        self._seg: Any = None
        if depth:
            self._depth = mujoco.Renderer(model, self.size, self.size)
            self._depth.enable_depth_rendering()
        if mask:
            self._seg = mujoco.Renderer(model, self.size, self.size)
            self._seg.enable_segmentation_rendering()
        self._geom_class = self._classify_geoms(model)

    @staticmethod
    def _classify_geoms(model: Any) -> np.ndarray:
        cls = np.full(model.ngeom + 1, MASK_BACKGROUND, dtype=np.uint8)  # last: no geom
        for g in range(model.ngeom):
            root = model.body(model.body_rootid[model.geom_bodyid[g]]).name
            if root in ROBOT_ROOTS:
                cls[g] = MASK_ROBOT
            elif root not in BACKGROUND_ROOTS and root != "mocap":
                cls[g] = MASK_OBJECT
        return cls

    def _orient(self, img: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(np.rot90(img, self.turns)) if self.turns else img

    @property
    def intrinsics(self) -> np.ndarray:
        return intrinsics(self._fovy, self.size, self.size)

    @property
    def extrinsics(self) -> np.ndarray:
        d = self._data
        return extrinsics(d.cam_xpos[self.cam_id], d.cam_xmat[self.cam_id], self.turns)

    def rgb(self) -> np.ndarray:
        self._rgb.update_scene(self._data, camera=self.cam_id)
        return self._orient(self._rgb.render())

    def depth(self) -> np.ndarray:
        assert self._depth is not None, "rig built without depth"
        self._depth.update_scene(self._data, camera=self.cam_id)
        return self._orient(self._depth.render().astype(np.float32, copy=False))

    def segmentation(self) -> np.ndarray:
        """[H, W] int32 geom id per pixel, -1 where no geom (sky, sites)."""
        assert self._seg is not None, "rig built without mask"
        self._seg.update_scene(self._data, camera=self.cam_id)
        seg = self._seg.render()
        ids = np.where(seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), seg[..., 0], -1)
        return self._orient(ids.astype(np.int32))

    def mask(self) -> np.ndarray:
        return self._geom_class[self.segmentation()]  # id -1 indexes the "no geom" slot

    def frame(self) -> Frame:
        return Frame(
            rgb=self.rgb(),
            depth=self.depth() if self._depth is not None else None,
            mask=self.mask() if self._seg is not None else None,
        )

    def close(self) -> None:
        for r in (self._rgb, self._depth, self._seg):
            if r is not None:
                r.close()
        self._depth = self._seg = None
