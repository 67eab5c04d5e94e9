"""One LIBERO task in the simulator: a clean start from an init state, steps, what a policy sees.

The environment is LIBERO's own (`ControlEnv`: robosuite 1.4, OSC_POSE control at 20 Hz,
LIBERO's success predicates), built once and reused across episodes:

- Reset is robosuite's soft reset (`hard_reset=False`, no model rebuild: a rebuild costs
  seconds per episode), followed by a *clean start*: the gripper's command integrator, the
  solver's warm start, controls and applied forces are zeroed before the init state is
  set. LIBERO's hard reset leaves the warm start of the random placement it samples
  (state differences of ~1e-14 after one step) and a soft reset alone keeps the previous
  episode's gripper command (differences of ~0.06).
- LIBERO places fixtures (cabinets, stoves, ...) at every reset by writing the model's
  body poses from NumPy's global generator (regions of about 2 cm), which an init state
  does not hold. The reset here draws them from a generator seeded with the episode's
  seed (the global generator is left as it was), and a replay restores the poses a demo
  was recorded with (its `model_file`). With both, an episode is a function of its init
  state, seed and actions only, bit for bit, whatever ran before it (tests check this).
- Observations are robosuite's, rendered inside `env.step` exactly as LIBERO's dataset
  script recorded its files; `observation()` maps them onto the names the readers give
  for LIBERO's HDF5 layout (see `policy_observation`).
- Only the cameras a policy reads are rendered (a second camera doubles the cost and
  changes nothing in the first's pixels).

Import this module only after `collage.envs.gl.configure_process` (it imports mujoco
through robosuite).
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from collage.data.options import orient
from collage.envs import gl
from collage.envs.libero.install import configure
from collage.envs.libero.tasks import ACTION_DIM, SETTLE_ACTION, LiberoTask, get_task
from collage.errors import UserError

log = logging.getLogger(__name__)

# Camera names as LIBERO's datasets (and so the readers) call them -> the model's camera.
DATASET_CAMERAS = {"agentview": "agentview", "eye_in_hand": "robot0_eye_in_hand"}
MASK_BACKGROUND, MASK_ROBOT, MASK_OBJECT = 0, 1, 2
ROBOT_PREFIXES = ("robot0_", "gripper0_", "mount0_")


def sim_camera(name: str) -> str:
    """The model camera behind a dataset camera name ("eye_in_hand" -> "robot0_eye_in_hand")."""
    return DATASET_CAMERAS.get(name, name)


def policy_observation(
    raw: dict[str, Any], cameras: Sequence[str], orientation: str = "as-stored"
) -> dict[str, np.ndarray]:
    """What a policy reads at one step, under the names the readers give LIBERO's files.

    LIBERO's HDF5 files (its `create_dataset.py`) store `obs/ee_pos` (robot0_eef_pos),
    `ee_ori` (the axis-angle of robot0_eef_quat), `ee_states` (both), `gripper_states`
    (robot0_gripper_qpos), `joint_states` (robot0_joint_pos) and `<camera>_rgb` frames as
    robosuite renders them (OpenGL rows, bottom first). The reader gives `ee_pos` and the
    rest by those names as float32 and frames oriented by `image_orientation`; so does
    this, from the live observation (plus robosuite's own `robot0_*` names, which
    robomimic-style LIBERO files use). `cameras` are dataset camera names.
    """
    import robosuite.utils.transform_utils as T

    pos = np.asarray(raw["robot0_eef_pos"], dtype=np.float64)
    ori = np.asarray(T.quat2axisangle(np.asarray(raw["robot0_eef_quat"])), dtype=np.float64)
    obs: dict[str, np.ndarray] = {
        "ee_pos": pos.astype(np.float32),
        "ee_ori": ori.astype(np.float32),
        "ee_states": np.hstack((pos, ori)).astype(np.float32),
        "gripper_states": np.asarray(raw["robot0_gripper_qpos"], dtype=np.float32),
        "joint_states": np.asarray(raw["robot0_joint_pos"], dtype=np.float32),
    }
    for key, value in raw.items():
        if key.startswith("robot0_") and not key.endswith("_image") and np.ndim(value) == 1:
            obs[key] = np.asarray(value, dtype=np.float32)
    for cam in cameras:
        frame = np.asarray(raw[f"{sim_camera(cam)}_image"], dtype=np.uint8)
        obs[f"image/{cam}"] = orient(frame, orientation, single=True)
    return obs


@dataclass(frozen=True)
class SimSpec:
    """Which env to build: task, model cameras rendered each step, their size, GL needs."""

    suite: str
    task: str
    cameras: tuple[str, ...] = ()  # model camera names
    height: int = 128
    width: int = 128
    render: bool = False  # an offscreen context (cameras, video, depth/mask rigs)


class DepthMaskRig:
    """Metric depth and a robot/object/background mask for one camera, in stored orientation.

    Rendered with MuJoCo's own `Renderer` (its depth conversion knows MuJoCo 3's reversed
    Z; robosuite 1.4's does not, and its segmentation overflows under NumPy 2) with
    robosuite's geom groups (visual geoms only, as the RGB is drawn) and no sites (robosuite
    hides them with a negative alpha, which the RGB honours and segmentation does not: the
    gripper's grip-site markers would cover the fingers), no multisampling (ids and depths
    are per pixel centre), flipped to robosuite's OpenGL row order, so a pixel here is the
    pixel of the RGB frame rendered from the same simulator data.
    """

    def __init__(self, sim: LiberoSim, camera: str, height: int, width: int) -> None:
        import mujoco

        model = sim.model
        self._data = sim.data
        self._robosuite = sim.env.sim._render_context_offscreen
        self._vopt = mujoco.MjvOption()
        self._vopt.geomgroup[:] = self._robosuite.vopt.geomgroup
        self._vopt.flags[:] = self._robosuite.vopt.flags
        self._vopt.sitegroup[:] = 0
        self.cam_id = int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera))
        saved = int(model.vis.quality.offsamples)
        model.vis.quality.offsamples = 0
        try:
            self._depth = mujoco.Renderer(model, height, width)
            self._seg = mujoco.Renderer(model, height, width)
        finally:
            model.vis.quality.offsamples = saved
        self._depth.enable_depth_rendering()
        self._seg.enable_segmentation_rendering()
        self._geom_class = sim.geom_classes()
        self._restore()

    def _restore(self) -> None:
        # robosuite renders into whichever GL context is current without making its own
        # current first: hand it back after each of ours.
        self._robosuite.gl_ctx.make_current()

    def depth(self) -> np.ndarray:
        """[H, W] float32 meters along the optical axis (planar z), stored orientation."""
        self._depth.update_scene(self._data, camera=self.cam_id, scene_option=self._vopt)
        out = np.ascontiguousarray(self._depth.render()[::-1])
        self._restore()
        return out

    def mask(self) -> np.ndarray:
        """[H, W] uint8: 1 robot, 2 objects and articulated fixtures, 0 else; stored orientation."""
        import mujoco

        self._seg.update_scene(self._data, camera=self.cam_id, scene_option=self._vopt)
        seg = self._seg.render()[::-1]
        self._restore()
        ids = np.where(seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), seg[..., 0], -1)
        return np.ascontiguousarray(self._geom_class[ids])  # id -1: the "no geom" slot

    def close(self) -> None:
        self._depth.close()
        self._seg.close()


class LiberoSim:
    """A LIBERO task's env; `start(init_state)`, then `step(action)`; `close()` when done."""

    def __init__(self, spec: SimSpec) -> None:
        configure()
        from libero.libero.envs.env_wrapper import ControlEnv

        self.spec = spec
        self.task: LiberoTask = get_task(spec.suite, spec.task)
        cams = list(spec.cameras)
        try:
            self.env = ControlEnv(
                bddl_file_name=str(self.task.bddl_file),
                has_renderer=False,
                has_offscreen_renderer=spec.render or bool(cams),
                use_camera_obs=bool(cams),
                camera_names=cams or ["agentview"],
                camera_heights=spec.height,
                camera_widths=spec.width,
                hard_reset=False,
                ignore_done=True,  # episodes end on success or our step limit
            )
        except Exception as err:
            if "camera" in str(err).lower():
                raise UserError(f"{self.task.name}: {err}") from err
            raise
        for cam in cams:
            self.check_camera(cam)
        self._rigs: dict[str, DepthMaskRig] = {}

    def check_camera(self, name: str) -> str:
        names = {self.model.camera(i).name for i in range(self.model.ncam)}
        if name not in names:
            raise UserError(
                f"camera {name!r}: not in LIBERO's scene (has {', '.join(sorted(names))})"
            )
        return name

    @property
    def model(self) -> Any:
        return self.env.sim.model._model

    @property
    def data(self) -> Any:
        return self.env.sim.data._data

    @property
    def state_size(self) -> int:
        return 1 + int(self.model.nq) + int(self.model.nv)

    def _clean(self) -> None:
        for robot in self.env.robots:
            robot.gripper.current_action = np.zeros(robot.gripper.dof)
        d = self.data
        d.qacc_warmstart[:] = 0.0
        d.ctrl[:] = 0.0
        d.qfrc_applied[:] = 0.0
        d.xfrc_applied[:] = 0.0

    def start(
        self,
        init_state: np.ndarray,
        settle_steps: int = 0,
        *,
        seed: int = 0,
        fixtures: dict[str, tuple[np.ndarray, np.ndarray]] | None = None,
    ) -> dict[str, Any]:
        """Reset, clean start at `init_state`, `settle_steps` no-op steps; the observation.

        `seed` draws LIBERO's fixture placement; `fixtures` (root body -> (pos, quat), see
        `fixture_poses`) overrides it with recorded poses.
        """
        state = np.asarray(init_state, dtype=np.float64)
        if state.shape != (self.state_size,):
            raise UserError(
                f"{self.task.name}: a state has {state.size} values, this task's model needs "
                f"{self.state_size} (1 + nq + nv): not a state of this task"
            )
        saved = np.random.get_state()
        np.random.seed(seed % 2**32)
        try:
            self.env.reset()
        finally:
            np.random.set_state(saved)
        m = self.model
        for body, (pos, quat) in (fixtures or {}).items():
            bid = int(m.body(body).id)
            m.body_pos[bid] = pos
            m.body_quat[bid] = quat
        self._clean()
        obs = self.env.set_init_state(state)
        for _ in range(settle_steps):
            obs, _, _, _ = self.env.step(np.asarray(SETTLE_ACTION))
        return obs

    def step(self, action: np.ndarray) -> tuple[dict[str, Any], bool]:
        """One policy step (20 Hz); (observation, LIBERO's success predicate)."""
        obs, _reward, done, _info = self.env.step(np.asarray(action, dtype=np.float64))
        return obs, bool(done)

    def set_state(self, state: np.ndarray) -> None:
        """Overwrite the simulator state (time, qpos, qvel), keeping controller state."""
        self.env.sim.set_state_from_flattened(np.asarray(state, dtype=np.float64))

    def get_state(self) -> np.ndarray:
        return np.asarray(self.env.sim.get_state().flatten(), dtype=np.float64)

    def frame(self, camera: str, size: int) -> np.ndarray:
        """An upright RGB frame of a model camera (for videos)."""
        img = self.env.sim.render(width=size, height=size, camera_name=self.check_camera(camera))
        return np.ascontiguousarray(img[::-1])

    def fixture_bodies(self) -> tuple[str, ...]:
        """Root bodies of the scene's fixtures (their poses are placed at reset)."""
        return tuple(f.root_body for f in self.env.env.fixtures_dict.values())

    def geom_classes(self) -> np.ndarray:
        """Mask class per geom id (+ a last slot for "no geom"): robot, object or background.

        Robot: bodies under the robot, its gripper and mount. Objects: LIBERO's objects and
        fixtures (cabinets, stoves, ...), by their root bodies. Background: the rest (the
        floor, walls, the table the scene stands on).
        """
        m = self.model
        env = self.env.env
        roots = {o.root_body for o in (*env.objects_dict.values(), *env.fixtures_dict.values())}
        cls = np.full(m.ngeom + 1, MASK_BACKGROUND, dtype=np.uint8)
        for g in range(m.ngeom):
            root = m.body(m.body_rootid[m.geom_bodyid[g]]).name
            if root.startswith(ROBOT_PREFIXES):
                cls[g] = MASK_ROBOT
            elif root in roots:
                cls[g] = MASK_OBJECT
        return cls

    def rig(self, camera: str) -> DepthMaskRig:
        if camera not in self._rigs:
            self._rigs[camera] = DepthMaskRig(self, camera, self.spec.height, self.spec.width)
        return self._rigs[camera]

    def close(self) -> None:
        for rig in self._rigs.values():
            rig.close()
        self._rigs.clear()
        self.env.close()


def check_action(out: Any, task: str) -> np.ndarray:
    """A policy's output as [h, 7] float64 actions, or a `ValueError` naming the task."""
    a = np.asarray(out, dtype=np.float64)
    if a.ndim == 1:
        a = a[None]
    if a.ndim != 2 or a.shape[1] != ACTION_DIM or a.shape[0] < 1:
        raise ValueError(
            f"{task}: policy returned shape {a.shape}; expected [{ACTION_DIM}] or [h, {ACTION_DIM}]"
        )
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{task}: policy returned non-finite actions")
    return a


class LiberoCache:
    """A worker's envs by spec (the least recently used one closed first)."""

    def __init__(self, backend: str, capacity: int = 1) -> None:
        self.backend = backend
        self.capacity = capacity
        self._sims: OrderedDict[SimSpec, LiberoSim] = OrderedDict()

    def sim(self, spec: SimSpec) -> LiberoSim:
        if spec.render or spec.cameras:
            gl.check_can_render(self.backend)
        gl.import_mujoco(self.backend)
        if spec in self._sims:
            self._sims.move_to_end(spec)
            return self._sims[spec]
        while len(self._sims) >= self.capacity:
            _, old = self._sims.popitem(last=False)
            old.close()
        self._sims[spec] = LiberoSim(spec)
        return self._sims[spec]

    def close(self) -> None:
        for sim in self._sims.values():
            sim.close()
        self._sims.clear()


def fixture_poses(
    model_xml: str, bodies: Sequence[str]
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """(pos, quat) of each named body in an MJCF text (robosuite's `model_file` of a demo).

    LIBERO's fixtures hang off the world body, so these are world poses; a body the XML
    lacks is left out (its sampled pose stays).
    """
    import xml.etree.ElementTree as ET

    try:
        root = ET.fromstring(model_xml)
    except ET.ParseError as err:
        raise UserError(f"model_file: not valid MJCF XML ({err})") from err
    wanted = set(bodies)
    out = {}
    for el in root.iter("body"):
        name = el.get("name")
        if name in wanted:
            pos = np.array([float(x) for x in el.get("pos", "0 0 0").split()])
            quat = np.array([float(x) for x in el.get("quat", "1 0 0 0").split()])
            out[name] = (pos, quat)
    return out
