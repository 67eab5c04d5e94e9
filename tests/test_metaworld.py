"""Meta-World demo generation and the evaluation harness (small: 2 tasks x 2 demos, 64²)."""

from __future__ import annotations

import importlib.util
import json
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest

from collage.envs.metaworld import (
    EVAL_SEED_BASE,
    INSTRUCTIONS,
    ML45_TEST,
    ML45_TRAIN,
    MT50,
    GenerateConfig,
    RandomPolicy,
    ScriptedExpertPolicy,
    demo_seed,
    eval_seed,
    evaluate,
    generate_demos,
    gl,
    rendering_available,
    resolve_tasks,
)
from collage.errors import UserError

if importlib.util.find_spec("metaworld") is None:
    pytest.skip("metaworld not installed (pip install -e '.[sim]')", allow_module_level=True)
# Choose this process's GL backend before anything imports mujoco: one that renders if
# any does here, else none (so the tests that do not render still run).
RENDER_OK, RENDER_REASON = rendering_available()
if not RENDER_OK:
    os.environ["MUJOCO_GL"] = gl.NO_RENDER
IN_PROCESS_BACKEND = gl.configure_process(render=RENDER_OK)
SIZE = 64
TASKS = ("reach", "door-unlock")
FAR = 10.0  # meters; farther than anything on the table, nearer than the far plane


@pytest.fixture(scope="module")
def can_render() -> None:
    if not RENDER_OK:
        pytest.skip(f"no headless OpenGL here: {RENDER_REASON}")


@pytest.fixture(scope="module")
def demos_dir(tmp_path_factory: pytest.TempPathFactory, can_render: None) -> Path:
    out = tmp_path_factory.mktemp("metaworld")
    report = generate_demos(
        GenerateConfig(out=out, tasks=TASKS, demos=2, image_size=SIZE, seed=3, workers=1)
    )
    assert sorted(p.name for p in report.written) == ["door-unlock.hdf5", "reach.hdf5"]
    return out


@pytest.fixture(scope="module")
def dataset(demos_dir: Path):
    from collage.data import open_dataset

    return open_dataset(demos_dir)


def in_process_can_render() -> None:
    if IN_PROCESS_BACKEND not in gl.RENDER_BACKENDS:
        pytest.skip(f"this test process runs MuJoCo with MUJOCO_GL={IN_PROCESS_BACKEND}")


# --- tables, splits, seeds -------------------------------------------------------------


def test_task_tables_cover_mt50() -> None:
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    assert len(MT50) == 50 and len(set(MT50)) == 50
    assert {f"{t}-v3" for t in MT50} == set(ALL_V3_ENVIRONMENTS)
    assert set(ML45_TEST) == {"bin-picking", "box-close", "hand-insert", "door-lock", "door-unlock"}
    assert len(ML45_TRAIN) == 45 and not set(ML45_TRAIN) & set(ML45_TEST)
    for task in MT50:
        text = INSTRUCTIONS[task]
        assert text and text == text.lower() and not text.endswith(".")
    assert len(set(INSTRUCTIONS.values())) == 50


def test_resolve_tasks() -> None:
    assert resolve_tasks(split="ml45-test") == ML45_TEST
    assert resolve_tasks(tasks="door-lock-v3, reach,door-lock") == ("door-lock", "reach")
    for bad in (
        {},
        {"split": "mt50", "tasks": "reach"},
        {"split": "ml10"},
        {"tasks": "fly"},
        {"tasks": " , "},
    ):
        with pytest.raises(UserError):
            resolve_tasks(**bad)


def test_demo_and_eval_seeds_are_disjoint() -> None:
    assert demo_seed(9_999, 99_999) < EVAL_SEED_BASE <= eval_seed(0, 0)
    assert eval_seed(9_999, 99_999) < 2**31
    with pytest.raises(UserError):
        demo_seed(10_000, 0)
    with pytest.raises(UserError):
        eval_seed(-1, 0)


# --- generated files -------------------------------------------------------------------


def test_dataset_opens_with_project_reader(dataset) -> None:
    assert len(dataset) == 4
    assert dataset.task_counts() == {"reach": 2, "door-unlock": 2}
    for ep in dataset:
        t = len(ep)
        assert ep.instruction == INSTRUCTIONS[ep.task]
        assert ep.attrs["success"] and ep.attrs["seed"] < EVAL_SEED_BASE
        assert t == ep.attrs["success_step"] + 1 + 10  # ends 10 steps after success
        state = np.asarray(ep.low_dim["state"])
        assert state.shape == (t, 39) and ep.actions.shape == (t, 4)
        np.testing.assert_allclose(ep.ee_pos, state[:, :3])
        np.testing.assert_allclose(ep.low_dim["gripper"], state[:, 3:4])
        assert np.all(np.abs(ep.actions) <= 1.0)
        cam = ep.cameras["corner"]
        assert cam.rgb.shape == (t, SIZE, SIZE, 3) and cam.rgb.dtype == np.uint8
        assert cam.depth.shape == (t, SIZE, SIZE) and cam.depth.dtype == np.float32
        assert cam.segmentation.shape == (t, SIZE, SIZE)
        assert cam.intrinsics.shape == (3, 3) and cam.extrinsics.shape == (4, 4)
    # Object and goal positions differ between the demos of a task.
    by_task: dict[str, list[str]] = {}
    for ep in dataset:
        by_task.setdefault(ep.task, []).append(ep.attrs["task_variation"])
    for variations in by_task.values():
        assert len(set(variations)) == len(variations)
        assert all(len(json.loads(v)) >= 3 for v in variations)


def test_images_are_upright(dataset) -> None:
    # Upright: the sky (nothing hit: far-plane depth) is at the top, the table at the bottom.
    for ep in dataset:
        depth = np.asarray(ep.cameras["corner"].depth[0])
        q = SIZE // 4
        assert (depth[:q] > FAR).mean() > 0.3
        assert (depth[-q:] > FAR).mean() == 0.0


def test_depth_is_metric_and_calibration_consistent(dataset) -> None:
    for ep in dataset:
        cam = ep.cameras["corner"]
        depth = np.asarray(cam.depth)
        near = depth[depth < FAR]
        assert near.min() > 0.2 and near.max() < 4.0  # the scene is ~1-2 m from the camera
        # The end effector projects onto robot pixels at its own depth.
        k, c2w = cam.intrinsics, cam.extrinsics
        w2c = np.linalg.inv(c2w)
        for t in (0, len(ep) - 1):
            p = w2c[:3, :3] @ ep.ee_pos[t] + w2c[:3, 3]
            u, v = (k @ (p / p[2]))[:2]
            ui, vi = round(u), round(v)
            assert 0 <= ui < SIZE and 0 <= vi < SIZE
            mask = np.asarray(cam.segmentation[t])
            patch = (slice(max(vi - 2, 0), vi + 3), slice(max(ui - 2, 0), ui + 3))
            assert (mask[patch] == 1).any()  # robot
            assert np.abs(depth[t][patch] - p[2]).min() < 0.05


def test_mask_marks_robot_and_objects(dataset) -> None:
    for ep in dataset:
        mask = np.asarray(ep.cameras["corner"].segmentation)
        fg = (mask > 0).mean(axis=(1, 2))
        assert np.all(fg > 0.02) and np.all(fg < 0.9)
        assert (mask == 1).any() and (mask == 2).any()  # robot and task objects
        assert set(np.unique(mask)) <= {0, 1, 2}


def test_rerun_skips_finished_tasks(demos_dir: Path) -> None:
    before = {p: p.stat().st_mtime_ns for p in demos_dir.glob("*.hdf5")}
    cfg = GenerateConfig(out=demos_dir, tasks=TASKS, demos=2, image_size=SIZE, seed=3, workers=1)
    report = generate_demos(cfg)
    assert not report.written and len(report.skipped) == 2
    assert before == {p: p.stat().st_mtime_ns for p in demos_dir.glob("*.hdf5")}
    with pytest.raises(UserError, match="other settings"):
        generate_demos(
            GenerateConfig(
                out=demos_dir, tasks=("reach",), demos=3, image_size=SIZE, seed=3, workers=1
            )
        )


def test_interrupted_run_leaves_no_complete_looking_file(tmp_path: Path, monkeypatch) -> None:
    from collage.data import Camera, LazyArray, open_dataset
    from collage.envs.metaworld import generate

    real = generate.to_episode
    built = []

    def interrupted(job, result):
        ep = real(job, result)
        built.append(ep.key)
        if len(built) == 2:  # the second demo's frames "fail" while the file is written

            def die(index):
                raise KeyboardInterrupt

            ep.cameras["corner"] = Camera(rgb=LazyArray((len(ep), 8, 8, 3), np.uint8, die))
        return ep

    # A temporary left by an earlier, killed run.
    (tmp_path / ".reach.hdf5.stale.partial").write_bytes(b"\x89HDF\r\n\x1a\n junk")
    cfg = GenerateConfig(out=tmp_path, tasks=("reach",), demos=2, render=False, workers=0)
    monkeypatch.setattr(generate, "to_episode", interrupted)
    with pytest.raises(KeyboardInterrupt):
        generate_demos(cfg)
    assert not list(tmp_path.glob("*.hdf5"))
    assert [p.name for p in tmp_path.iterdir()] == [".reach.hdf5.stale.partial"]
    with pytest.raises(UserError):
        open_dataset(tmp_path)  # nothing a reader takes for data
    monkeypatch.setattr(generate, "to_episode", real)
    report = generate_demos(cfg)  # the rerun does the task again
    assert [p.name for p in report.written] == ["reach.hdf5"]
    ds = open_dataset(tmp_path)
    assert len(ds) == 2 and not ds[0].cameras


def test_cli_generate(tmp_path: Path, capsys) -> None:
    from collage.cli import main

    args = [
        "generate",
        "metaworld",
        "--out",
        str(tmp_path),
        "--tasks",
        "reach",
        "--demos",
        "1",
        "--no-render",
        "--workers",
        "0",
    ]
    assert main(args) == 0
    assert (tmp_path / "reach.hdf5").is_file()
    assert main([*args[:4], "--split", "mt50", *args[4:]]) == 2
    assert "exactly one" in capsys.readouterr().err


# --- evaluation ------------------------------------------------------------------------


def test_expert_succeeds_and_seeds_avoid_demos() -> None:
    result = evaluate(ScriptedExpertPolicy("reach"), "reach-v3", episodes=3, seed=1, workers=0)
    assert result.success_rate == 1.0
    assert [r.seed for r in result.episodes] == [eval_seed(1, e) for e in range(3)]
    assert all(r.success and 0 < r.steps < 500 for r in result.episodes)


def test_random_policy_scores_near_zero() -> None:
    result = evaluate(RandomPolicy(0), "door-unlock", episodes=3, seed=0, workers=0, max_steps=200)
    assert result.success_rate <= 1 / 3
    assert all(r.steps == 200 for r in result.episodes if not r.success)


def test_evaluate_is_deterministic_in_workers_without_rendering(monkeypatch) -> None:
    kw = {"episodes": 4, "seed": 2, "max_steps": 60}
    inline = evaluate(RandomPolicy(5), "reach", workers=0, **kw)
    # MUJOCO_GL=disable in the workers: any render would fail, so none happened.
    monkeypatch.setenv("MUJOCO_GL", "disable")
    pooled = evaluate(RandomPolicy(5), "reach", workers=2, **kw)
    assert pooled.episodes == inline.episodes
    expert = evaluate(ScriptedExpertPolicy("reach"), "reach", workers=2, **kw)
    assert expert.success_rate == 1.0


class ChunkPolicy:
    """Zero-motion chunks of 5 steps; counts its calls."""

    cameras: tuple[str, ...] = ()

    def __init__(self) -> None:
        self.calls = 0

    def reset(self) -> None:
        pass

    def __call__(self, history: Sequence[dict], instruction: str) -> np.ndarray:
        self.calls += 1
        assert len(history) == 1 + 5 * (self.calls - 1)
        assert instruction == INSTRUCTIONS["door-lock"]
        return np.zeros((5, 4), dtype=np.float32)


def test_action_chunks_run_open_loop() -> None:
    policy = ChunkPolicy()
    result = evaluate(policy, "door-lock", episodes=1, workers=0, max_steps=20)
    assert result.episodes[0].steps == 20 and policy.calls == 4


def test_bad_policy_output_and_video_path(tmp_path: Path) -> None:
    class Bad(ChunkPolicy):
        def __call__(self, history, instruction):
            return np.zeros(3)

    with pytest.raises(ValueError, match="expected"):
        evaluate(Bad(), "reach", episodes=1, workers=0, max_steps=5)
    with pytest.raises(UserError):
        evaluate(ChunkPolicy(), "reach", episodes=1, workers=0, video_path=tmp_path / "v.avi")
    (tmp_path / "v.gif").write_bytes(b"")
    with pytest.raises(UserError, match="exists"):
        evaluate(ChunkPolicy(), "reach", episodes=1, workers=0, video_path=tmp_path / "v.gif")


class CameraExpert(ScriptedExpertPolicy):
    """The expert, checking the frames it is handed."""

    cameras = ("corner",)

    def __call__(self, history, instruction):
        img = history[-1]["image/corner"]
        assert img.shape == (SIZE, SIZE, 3) and img.dtype == np.uint8
        return super().__call__(history, instruction)


def test_camera_policy_and_video(tmp_path: Path, can_render: None, dataset) -> None:
    in_process_can_render()
    import imageio.v3 as iio

    video = tmp_path / "rollout.gif"
    result = evaluate(
        CameraExpert("reach"),
        "reach",
        episodes=1,
        workers=0,
        image_size=SIZE,
        video_path=video,
        video_size=48,
    )
    assert result.success_rate == 1.0 and result.video_path == video
    frames = iio.imread(video)
    assert frames.shape == (result.episodes[0].steps + 1, 48, 48, 3)


def test_depth_matches_ray_casting(can_render: None) -> None:
    in_process_can_render()
    import mujoco

    from collage.envs.metaworld.render import CameraRig
    from collage.envs.metaworld.sim import TaskSim

    sim = TaskSim.make("door-lock")
    sim.reset(demo_seed(0, 0))
    rig = CameraRig(sim.model, sim.data, "corner", SIZE, depth=True, mask=True)
    try:
        depth, seg = rig.depth(), rig.segmentation()
        k, c2w = rig.intrinsics, rig.extrinsics
        geom = np.zeros(1, np.int32)
        hits = 0
        for v in range(4, SIZE, 9):
            for u in range(4, SIZE, 9):
                ray = c2w[:3, :3] @ np.array(
                    [(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], 1.0]
                )
                dist = mujoco.mj_ray(
                    sim.model, sim.data, c2w[:3, 3], ray / np.linalg.norm(ray), None, 1, -1, geom
                )
                if dist < 0 or geom[0] != seg[v, u]:
                    continue  # sky, or a pixel on an edge
                hits += 1
                z = dist / np.linalg.norm(ray)  # planar depth along the optical axis
                assert abs(depth[v, u] - z) < 1e-3
        assert hits > 20
    finally:
        rig.close()
        sim.close()


def test_seeded_reset_is_independent_of_earlier_episodes() -> None:
    from collage.envs.metaworld.sim import TaskSim

    sim = TaskSim.make("pick-place")

    def rollout(seed: int) -> np.ndarray:
        obs, _ = sim.reset(seed)
        states = [obs]
        for _ in range(25):
            obs, _, _ = sim.step(sim.expert_action(obs))
            states.append(obs)
        return np.stack(states)

    try:
        first = rollout(7)
        other = rollout(8)
        again = rollout(7)
    finally:
        sim.close()
    np.testing.assert_array_equal(first, again)
    assert not np.allclose(first[0, 4:7], other[0, 4:7])  # the puck starts elsewhere
