"""Replay a LIBERO dataset's stored states: the same demos, with depth, masks and calibration.

LIBERO's HDF5 files hold RGB but no depth or segmentation, which the shape modality needs.
Each demo's `states` are replayed in the task's scene and every step is rendered again:

- Alignment. LIBERO's `create_dataset.py` records row t's observation *after* action t,
  from `states[t]` (the state before it): inside `env.step`, where robosuite renders
  before the step's last kinematics update. So row t is rendered here the same way: the
  simulator is set to `states[t]`, action t is stepped, and the step's own observation
  gives the RGB; depth and mask are rendered from that very simulator data. For a file
  recorded here (tests) the replayed RGB equals the stored RGB exactly; for the official
  files (rendered on other GPUs with an older MuJoCo) it is close, and each demo carries
  the agreement (`replay_rgb_equal`: fraction of pixels equal, `replay_rgb_mae`).
- Orientation. Depth and mask are stored in the stored RGB's orientation (robosuite's
  OpenGL rows), so the reader's `image_orientation` turns all streams alike; the
  intrinsics describe the stored frames (a vertical flip of the upright pinhole: fy < 0)
  and the reader carries them through the orientation it applies
  (`collage.data.options.orient_intrinsics`). Extrinsics (camera-to-world, OpenCV axes)
  are written for cameras fixed in the world; a camera on the robot (eye_in_hand) moves,
  and gets intrinsics only.
- Depth: meters along the optical axis; mask: 1 robot, 2 objects and articulated
  fixtures, 0 background (floor, walls, the table), as Meta-World's generator writes them.

The output is written through `collage.data.write_robomimic` (the project's layout,
atomically): the stored RGB, actions, low-dim observations and states unchanged, plus
`<camera>_depth`, `<camera>_mask` and `camera/<camera>/{intrinsics,extrinsics}`.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from collage.atomic import check_output, make_dir
from collage.data.options import orient_intrinsics
from collage.envs.libero.install import require
from collage.envs.libero.sim import LiberoCache, LiberoSim, SimSpec, sim_camera
from collage.envs.libero.tasks import SUITES, LiberoTask, check_suite, find_task, get_task
from collage.errors import UserError
from collage.progress import bar as progress_bar
from collage.progress import track

log = logging.getLogger(__name__)

GENERATOR = "collage.envs.libero.replay"
STORED_ORIENTATION = "flip-vertical"  # robosuite's OpenGL rows are the upright image flipped


@dataclass(frozen=True)
class ReplayJob:
    source: Path
    out: Path
    suite: str | None = None
    task: str | None = None
    overwrite: bool = False


@dataclass(frozen=True)
class ReplayResult:
    source: Path
    out: Path
    task: str
    episodes: int
    frames: int
    rgb_equal: float  # fraction of stored RGB pixels the replay reproduced exactly
    rgb_mae: float  # mean absolute difference, 0..255
    seconds: float  # the whole file
    build_seconds: float  # of which building the scene (once per task and worker)


@dataclass
class ReplayReport:
    written: list[ReplayResult] = field(default_factory=list)
    skipped: list[Path] = field(default_factory=list)


def _data_attr(path: Path, name: str) -> str | None:
    import h5py

    try:
        with h5py.File(path, "r") as f:
            value = f["data"].attrs.get(name) if "data" in f else None
    except OSError:
        return None
    if isinstance(value, bytes):
        value = value.decode("utf-8", errors="replace")
    return value if isinstance(value, str) else None


def source_task(path: Path, instruction: str, suite: str | None, task: str | None) -> LiberoTask:
    """The LIBERO task a file's demos were recorded in.

    `task` (with `suite`, or searched in every suite) wins; else the file's
    `bddl_file_name` (LIBERO's files record it), else its name (`<task>_demo.hdf5`), else
    its instruction.
    """
    suites = (check_suite(suite),) if suite else SUITES
    if task:
        for s in suites:
            try:
                return get_task(s, task)
            except UserError:
                continue
        raise UserError(f"--task {task!r}: not a task of {', '.join(suites)}")
    bddl = _data_attr(path, "bddl_file_name")
    if bddl:
        try:
            return find_task(file=Path(bddl).name, suites=suites)
        except UserError:
            pass  # a custom task's BDDL: fall back to the name and the instruction
    return find_task(file=path, instruction=instruction, suites=suites)


def _camera_sizes(ep: Any, where: str) -> dict[str, tuple[int, int]]:
    sizes = {}
    for name, cam in ep.cameras.items():
        if cam.rgb is not None:
            sizes[name] = (int(cam.rgb.shape[1]), int(cam.rgb.shape[2]))
    if not sizes:
        raise UserError(f"{where}: no RGB camera to replay")
    if len(set(sizes.values())) > 1:
        raise UserError(f"{where}: cameras of different sizes {sizes}; replay needs one size")
    return sizes


@dataclass(frozen=True)
class _Recorded:
    """What the reader does not keep: the exact (float64) actions, the demo's MJCF."""

    actions: np.ndarray
    model_xml: str | None


def _recorded(f: Any, demo: str, where: str) -> _Recorded:
    try:
        group = f[f"data/{demo}"]
        actions = np.asarray(group["actions"][()], dtype=np.float64)
        xml = group.attrs.get("model_file")
    except (OSError, KeyError) as err:
        raise UserError(f"{where}: cannot read data/{demo} ({err})") from err
    if isinstance(xml, bytes):
        xml = xml.decode("utf-8", errors="replace")
    return _Recorded(actions, xml if isinstance(xml, str) and xml else None)


def _replay_episode(
    sim: LiberoSim, ep: Any, rec: _Recorded, cameras: dict[str, str], where: str
) -> tuple[Any, int, int]:
    """The episode with depth, masks and calibration; (episode, equal pixels, abs diff sum)."""
    from collage.data import Camera, Episode
    from collage.envs.calibration import extrinsics, intrinsics
    from collage.envs.libero.sim import fixture_poses

    if ep.states is None:
        raise UserError(f"{where}: episode {ep.key!r} has no simulator states to replay")
    states = np.asarray(ep.states, dtype=np.float64)
    actions = rec.actions  # the reader's are float32; the simulator was driven by these
    t = len(ep)
    if actions.shape != (t, 7):
        raise UserError(f"{where}: episode {ep.key!r}: actions {actions.shape}, expected [{t}, 7]")
    fixtures = None
    if rec.model_xml is not None:
        fixtures = fixture_poses(rec.model_xml, sim.fixture_bodies())
    elif sim.fixture_bodies():
        log.warning(
            "%s: episode %s has no model_file; fixture poses are LIBERO's sampled ones",
            where,
            ep.key,
        )
    rgb: dict[str, list[np.ndarray]] = {c: [] for c in cameras}
    depth: dict[str, list[np.ndarray]] = {c: [] for c in cameras}
    mask: dict[str, list[np.ndarray]] = {c: [] for c in cameras}
    sim.start(states[0], fixtures=fixtures)
    for j in range(t):
        sim.set_state(states[j])
        raw, _ = sim.step(actions[j])
        for name, cam in cameras.items():
            rgb[name].append(np.asarray(raw[f"{cam}_image"], dtype=np.uint8))
            rig = sim.rig(cam)
            depth[name].append(rig.depth())
            mask[name].append(rig.mask())
    out_cams = {}
    equal = diff = 0
    model, data = sim.model, sim.data
    h, w = sim.spec.height, sim.spec.width
    for name, cam in cameras.items():
        stored = np.asarray(ep.cameras[name].rgb[slice(None)], dtype=np.uint8)
        mine = np.stack(rgb[name])
        equal += int(np.all(mine == stored, axis=-1).sum())
        diff += int(np.abs(mine.astype(np.int16) - stored.astype(np.int16)).sum())
        cid = sim.rig(cam).cam_id
        k = orient_intrinsics(
            intrinsics(float(model.cam_fovy[cid]), h, w), STORED_ORIENTATION, h, w
        )
        fixed = int(model.cam_bodyid[cid]) == 0
        out_cams[name] = Camera(
            rgb=ep.cameras[name].rgb,
            depth=np.stack(depth[name]),
            segmentation=np.stack(mask[name]),
            intrinsics=k,
            extrinsics=extrinsics(data.cam_xpos[cid], data.cam_xmat[cid]) if fixed else None,
        )
    pixels = t * len(cameras) * h * w
    attrs = dict(ep.attrs)
    attrs["replay_rgb_equal"] = equal / pixels
    attrs["replay_rgb_mae"] = diff / (3 * pixels)
    out = Episode(
        key=ep.key,
        instruction=ep.instruction,
        actions=ep.actions,
        ee_pos=ep.ee_pos,
        low_dim=ep.low_dim,
        cameras=out_cams,
        provenance=ep.provenance,
        attrs=attrs,
        states=ep.states,
    )
    return out, equal, diff


def replay_file(job: ReplayJob, cache: LiberoCache) -> ReplayResult:
    """Replay one file's demos into `job.out` (worker function; see `replay_dataset`)."""
    from collage.data import open_dataset, write_robomimic
    from collage.data.hdf5_reader import read_env_args

    start = time.perf_counter()
    ds = open_dataset(job.source)
    where = str(job.source)
    if not len(ds):
        raise UserError(f"{where}: no episodes")
    first = ds[0]
    task = source_task(job.source, first.instruction, job.suite, job.task)
    sizes = _camera_sizes(first, where)
    cameras = {name: sim_camera(name) for name in sorted(sizes)}
    h, w = next(iter(sizes.values()))
    built = time.perf_counter()
    sim = cache.sim(SimSpec(task.suite, task.name, tuple(cameras.values()), h, w, render=True))
    built = time.perf_counter() - built
    totals = {"frames": 0, "equal": 0, "diff": 0}

    import h5py

    demos = [r.demo for r in ds.meta["index"].records]

    def episodes() -> Iterator[Any]:
        with h5py.File(job.source, "r") as f:
            for i in track(
                range(len(ds)),
                desc=f"replay {job.source.name[:40]}",
                unit="demo",
                leave=False,
                disable=None,
            ):
                ep = ds[i]
                if _camera_sizes(ep, where) != sizes:
                    raise UserError(f"{where}: episode {ep.key!r} has other cameras than the first")
                rec = _recorded(f, demos[i], where)
                out, equal, diff = _replay_episode(sim, ep, rec, cameras, where)
                totals["frames"] += len(ep)
                totals["equal"] += equal
                totals["diff"] += diff
                yield out

    meta = read_env_args(job.source) or {"env_name": task.name, "type": 1, "env_kwargs": {}}
    meta = {
        **meta,
        "collage_replay": {
            "generator": GENERATOR,
            "suite": task.suite,
            "task": task.name,
            "source": str(job.source),
        },
    }
    write_robomimic(job.out, episodes(), overwrite=job.overwrite, env_meta=meta)
    pixels = max(1, totals["frames"] * len(cameras) * h * w)
    result = ReplayResult(
        source=job.source,
        out=job.out,
        task=task.name,
        episodes=len(ds),
        frames=totals["frames"],
        rgb_equal=totals["equal"] / pixels,
        rgb_mae=totals["diff"] / (3 * pixels),
        seconds=time.perf_counter() - start,
        build_seconds=built,
    )
    log.info(
        "%s: %d demos, %d frames replayed in %.1f s; RGB equal on %.2f%% of pixels "
        "(mean abs diff %.3f)",
        job.out,
        result.episodes,
        result.frames,
        result.seconds,
        100 * result.rgb_equal,
        result.rgb_mae,
    )
    return result


def replay_dataset(
    source: str | Path,
    out: str | Path,
    *,
    suite: str | None = None,
    task: str | None = None,
    workers: int = 0,
    overwrite: bool = False,
) -> ReplayReport:
    """Replay one LIBERO file (into the file `out`) or a folder of them (into the folder `out`,
    same relative names; files already there are skipped unless `overwrite`)."""
    from collage.data.hdf5_reader import hdf5_files
    from collage.envs.workers import run_all

    require()
    src = Path(source).expanduser()
    dst = Path(out).expanduser()
    if not src.exists():
        raise UserError(f"--replay: {src} does not exist")
    if suite:
        check_suite(suite)
    report = ReplayReport()
    jobs: list[ReplayJob] = []
    if src.is_dir():
        if dst.exists() and not dst.is_dir():
            raise UserError(f"--out: {dst} is a file; replaying a folder needs a folder")
        files = hdf5_files(src)
        if not files:
            raise UserError(f"--replay: no HDF5 files in {src}")
        make_dir(dst)
        for f in files:
            target = dst / f.relative_to(src)
            if target.exists() and not overwrite:
                report.skipped.append(target)
                continue
            check_output(target, overwrite=overwrite)
            jobs.append(ReplayJob(f, target, suite, task, overwrite))
    else:
        target = dst / src.name if dst.is_dir() else dst
        if target.resolve() == src.resolve():
            raise UserError(f"--out: {target} is the file being replayed")
        check_output(target, overwrite=overwrite)
        jobs.append(ReplayJob(src, target, suite, task, overwrite))
    with progress_bar(total=len(jobs), desc="libero replay", unit="file", disable=None) as bar:
        for _job, result in run_all(
            replay_file, jobs, workers=workers, render=True, cache=LiberoCache
        ):
            report.written.append(result)
            bar.update(1)
    report.written.sort(key=lambda r: str(r.out))
    return report


def describe(result: ReplayResult) -> str:
    """One line for the CLI."""
    rate = result.frames / max(result.seconds - result.build_seconds, 1e-9)
    return (
        f"wrote {result.out} ({result.episodes} demos, {result.frames} frames in "
        f"{result.seconds:.1f} s, {rate:.1f} frames/s after building the scene; replayed RGB "
        f"equal to the stored RGB on {100 * result.rgb_equal:.2f}% of pixels, mean abs diff "
        f"{result.rgb_mae:.3f})"
    )
