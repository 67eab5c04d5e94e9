"""LIBERO: tasks, init states, the evaluation harness, train/eval parity, replay with depth.

Short horizons (tens of steps) on two libero_10 scenes: a living room without fixtures
(the recorded episode) and a kitchen with fixtures (placement and worker determinism).
Skips, naming the reason, only where LIBERO is not installed (`make libero`; `make test`
installs it) or nothing can render here.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from collage.cli import main as cli_main
from collage.data import ReaderOptions, open_dataset
from collage.data.options import orient_intrinsics
from collage.envs import gl
from collage.envs.libero import (
    MAX_STEPS,
    SUITES,
    available,
    episode_seed,
    evaluate,
    get_task,
    init_state_index,
    init_states,
    match_task,
    suite_tasks,
)
from collage.envs.libero.record import record_official
from collage.envs.libero.sim import LiberoSim, SimSpec, fixture_poses
from collage.errors import UserError
from libero_helpers import ReplayPolicy, TrajectoryLogger

LIBERO_OK, LIBERO_WHY = available()
if not LIBERO_OK:
    pytest.skip(f"LIBERO not installed ({LIBERO_WHY}): `make libero`", allow_module_level=True)
RENDER_OK, RENDER_REASON = gl.rendering_available()
if not RENDER_OK:
    pytest.skip(f"no headless OpenGL here: {RENDER_REASON}", allow_module_level=True)
# Before anything imports mujoco (robosuite does, on first use).
BACKEND = gl.configure_process(render=True)
if BACKEND not in gl.RENDER_BACKENDS:
    pytest.skip(f"this test process runs MuJoCo with MUJOCO_GL={BACKEND}", allow_module_level=True)

SUITE = "libero_10"
SCENE = suite_tasks(SUITE)[0]  # LIVING_ROOM_SCENE2 ...: no fixtures
KITCHEN = suite_tasks(SUITE)[3]  # KITCHEN_SCENE4 ...: a cabinet and a wine rack
CAMERAS = ("agentview", "eye_in_hand")
STEPS = 12
ORIENTATION = "rotate-180"  # what configs/libero10.toml reads LIBERO's files with


# --- suites, tasks, init states (no simulator) -----------------------------------------


def test_suites_tasks_and_init_states() -> None:
    sizes = {s: len(suite_tasks(s)) for s in SUITES}
    assert sizes == {
        "libero_spatial": 10,
        "libero_object": 10,
        "libero_goal": 10,
        "libero_10": 10,
        "libero_90": 90,
    }
    assert MAX_STEPS == {
        "libero_spatial": 220,
        "libero_object": 280,
        "libero_goal": 300,
        "libero_10": 520,
        "libero_90": 400,
    }
    for t in suite_tasks(SUITE):
        states = init_states(SUITE, t.name)
        assert states.shape[0] == 50 and states.ndim == 2, t.name
    assert [init_state_index(e, 50) for e in (0, 49, 50, 51)] == [0, 49, 0, 1]
    assert episode_seed(2, 7) == 200_007
    with pytest.raises(UserError, match="not a LIBERO suite"):
        suite_tasks("libero_11")


def test_instructions_are_libero_own() -> None:
    """Our BDDL `(:language ...)` parse equals LIBERO's own `get_problem_info` everywhere."""
    from libero.libero.envs.bddl_utils import get_problem_info

    for suite in SUITES:
        for t in suite_tasks(suite):
            assert t.instruction == get_problem_info(str(t.bddl_file))["language_instruction"]


def test_match_task_by_file_name_and_instruction() -> None:
    t = suite_tasks(SUITE)[5]
    assert match_task(SUITE, file=f"/data/libero_10/{t.name}_demo.hdf5") == t
    assert match_task(SUITE, file="/x/renamed.hdf5", instruction=t.instruction.upper() + ".") == t
    assert get_task(SUITE, f"{t.name}_demo") == t == get_task(SUITE, "5")
    with pytest.raises(UserError, match=r"^/x/other.hdf5: no libero_10 task matches") as err:
        match_task(SUITE, file="/x/other.hdf5", instruction="dance")
    assert "\n" not in str(err.value)
    # LIBERO-90 has instructions shared by several scenes: the file name must decide.
    with pytest.raises(UserError, match="is that of 2 libero_90 tasks"):
        match_task("libero_90", instruction="open the top drawer of the cabinet")


# --- a recorded episode in LIBERO's own file layout --------------------------------------


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory):
    """An episode recorded into LIBERO's HDF5 layout, and the simulator it ran in."""
    folder = tmp_path_factory.mktemp("libero")
    sim = LiberoSim(
        SimSpec(SUITE, SCENE.name, ("agentview", "robot0_eye_in_hand"), 128, 128, render=True)
    )
    actions = np.random.default_rng(11).uniform(-1.0, 1.0, size=(STEPS, 7))
    rec = record_official(
        folder / f"{SCENE.name}_demo.hdf5",
        sim,
        init_states(SUITE, SCENE.name)[0],
        actions,
        seed=episode_seed(0, 0),
    )
    yield rec, sim
    sim.close()


def test_official_layout_is_read_with_states(recorded) -> None:
    rec, _ = recorded
    ep = open_dataset(rec.path)[0]
    assert ep.instruction == SCENE.instruction
    assert sorted(ep.cameras) == list(CAMERAS)
    assert sorted(ep.low_dim) == ["ee_ori", "ee_states", "gripper_states", "joint_states"]
    assert np.array_equal(ep.states, rec.states) and ep.states.dtype == np.float64
    assert ep.cameras["agentview"].rgb.shape == (STEPS, 128, 128, 3)
    assert match_task(SUITE, file=rec.path, instruction=ep.instruction) == SCENE


def test_harness_hands_the_policy_what_the_reader_gives(recorded, tmp_path: Path) -> None:
    """Train/eval parity: the file's row t (LIBERO records the observation after action t)
    equals the observation the harness hands the policy after action t: frames (camera
    names, 128², orientation), low-dim values under the file's names, instruction."""
    rec, _ = recorded
    ep = open_dataset(rec.path, ReaderOptions(image_orientation=ORIENTATION))[0]
    policy = ReplayPolicy(np.vstack([rec.actions, np.zeros((1, 7))]), CAMERAS)
    video = tmp_path / "episode0.gif"
    result = evaluate(
        policy,
        SCENE.name,
        suite=SUITE,
        episodes=1,
        seed=0,
        workers=0,
        max_steps=STEPS + 1,
        settle_steps=0,
        image_orientation=ORIENTATION,
        video_path=video,
        video_size=64,
    )
    seen = policy.history
    assert len(seen) == STEPS + 1 and result.episodes[0].steps == STEPS + 1
    assert set(policy.instructions) == {ep.instruction} == {result.instruction}
    for t in range(STEPS):
        obs = seen[t + 1]
        assert np.array_equal(obs["ee_pos"], ep.ee_pos[t]), t
        for key, values in ep.low_dim.items():
            assert obs[key].dtype == values.dtype and np.array_equal(obs[key], values[t]), key
        for cam in CAMERAS:
            assert np.array_equal(obs[f"image/{cam}"], ep.cameras[cam].rgb[t]), (cam, t)
    # The orientation really is the reader's: stored rows are the other way up.
    raw = open_dataset(rec.path)[0].cameras["agentview"].rgb[0]
    assert not np.array_equal(raw, seen[1]["image/agentview"])
    import imageio.v3 as iio

    frames = iio.imread(video, index=None)
    assert frames.shape[0] == STEPS + 2 and frames.shape[1:3] == (64, 64)


def test_a_policy_trained_on_the_file_rolls_out_in_libero(recorded, tmp_path: Path) -> None:
    """configs/libero10.toml's policy inputs, end to end: trained on the LIBERO-layout file
    as the reader gives it, loaded as a checkpoint, rolled out in the simulator."""
    from collage.policy.config import (
        OptimConfig,
        TrainConfig,
        TrainDataConfig,
        TrainRunConfig,
        model_profile,
    )
    from collage.policy.rollout import load_policy
    from collage.policy.train import train_final
    from policy_synth import TEXT_DIM, hash_text_encoder

    rec, _ = recorded
    ds = open_dataset(rec.path, ReaderOptions(image_orientation=ORIENTATION))
    model = model_profile(
        "cpu",
        text_dim=TEXT_DIM,
        embed_dim=32,
        num_layers=1,
        num_heads=2,
        lowdim_hidden=32,
        resnet_width=16,
        image_size=32,
        obs_keys=("ee_pos", "gripper_states", "joint_states"),
        cameras=CAMERAS,
    )
    run = TrainRunConfig(
        out=str(tmp_path / "policy"),
        data=TrainDataConfig(mode="target", target="t"),
        model=model,
        optim=OptimConfig(),
        train=TrainConfig(steps=2, batch_size=4),
    )
    ckpt = train_final(run, ds, text_encoder=hash_text_encoder, progress=False)
    policy = load_policy(ckpt)
    res = evaluate(
        policy,
        SCENE.name,
        suite=SUITE,
        episodes=1,
        workers=0,
        max_steps=6,
        settle_steps=0,
        image_orientation=ORIENTATION,
    )
    assert res.instruction == ds[0].instruction and res.episodes[0].steps == 6


def test_replaying_actions_reproduces_the_recorded_states(recorded) -> None:
    rec, sim = recorded
    other = init_states(SUITE, SCENE.name)[7]
    for warmup in (None, other):  # whatever episode ran before in the same simulator
        if warmup is not None:
            sim.start(warmup, seed=3)
            for a in np.random.default_rng(1).uniform(-1, 1, size=(3, 7)):
                sim.step(a)
        sim.start(rec.init_state, seed=episode_seed(0, 0))
        for t, action in enumerate(rec.actions):
            assert np.array_equal(sim.get_state(), rec.states[t]), t
            sim.step(action)
        assert np.array_equal(sim.get_state(), rec.final_state)


def test_generate_replay_adds_aligned_depth_masks_calibration(
    recorded, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rec, _ = recorded
    out = tmp_path / "replayed" / rec.path.name
    code = cli_main(["generate", "libero", "--replay", str(rec.path), "--out", str(out)])
    printed, err = capsys.readouterr()
    assert code == 0, err
    assert "equal to the stored RGB on 100.00% of pixels" in printed
    src, ep = open_dataset(rec.path)[0], open_dataset(out)[0]
    assert ep.attrs["replay_rgb_equal"] == 1.0 and ep.attrs["replay_rgb_mae"] == 0.0
    assert np.array_equal(ep.states, src.states) and np.array_equal(ep.actions, src.actions)
    for key in src.low_dim:
        assert np.array_equal(ep.low_dim[key], src.low_dim[key])
    for cam in CAMERAS:
        c = ep.cameras[cam]
        assert np.array_equal(np.asarray(c.rgb), np.asarray(src.cameras[cam].rgb))
        depth, mask = np.asarray(c.depth), np.asarray(c.segmentation)
        assert depth.shape == mask.shape == (STEPS, 128, 128) and depth.dtype == np.float32
        assert np.all(np.isfinite(depth)) and depth.min() > 0
        assert set(np.unique(mask)) <= {0, 1, 2} and mask.dtype == np.uint8
        assert c.intrinsics[1, 1] < 0 < c.intrinsics[0, 0]  # stored rows are bottom first
    assert np.count_nonzero(np.asarray(ep.cameras["agentview"].segmentation) == 1) > 100
    assert np.count_nonzero(np.asarray(ep.cameras["agentview"].segmentation) == 2) > 100
    assert ep.cameras["eye_in_hand"].extrinsics is None  # it moves with the hand
    # Orientation and calibration: the end effector, projected with the stored frames'
    # calibration, lands beside robot pixels (its fingers) as deep as it is.
    cam = ep.cameras["agentview"]
    k, cam_to_world = cam.intrinsics, cam.extrinsics
    mask, depth = np.asarray(cam.segmentation), np.asarray(cam.depth)
    for t in (0, STEPS - 1):
        p = np.linalg.inv(cam_to_world) @ np.append(ep.ee_pos[t].astype(np.float64), 1.0)
        u, v = (k @ (p[:3] / p[2]))[:2]
        vv, uu = np.nonzero(mask[t] == 1)
        near = np.hypot(uu - u, vv - v) < 12  # the open fingers are ~9 px off the grip site
        assert near.any(), t  # robot pixels around the projected gripper: its fingers,
        assert abs(depth[t][vv[near], uu[near]].min() - p[2]) < 0.08  # at the gripper's depth
    # Read upright, the calibration follows the frames (focal lengths positive again).
    upright = open_dataset(out, ReaderOptions(image_orientation="flip-vertical"))[0]
    k_up = upright.cameras["agentview"].intrinsics
    assert k_up[0, 0] > 0 and k_up[1, 1] > 0
    assert np.allclose(k_up, orient_intrinsics(k, "flip-vertical", 128, 128))
    # Nothing is overwritten; a file without states is refused in one line.
    assert cli_main(["generate", "libero", "--replay", str(rec.path), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "already exists" in err and len(err.strip().splitlines()) == 1
    nostates = tmp_path / "nostates.hdf5"
    import h5py

    with h5py.File(rec.path, "r") as f, h5py.File(nostates, "w") as g:
        f.copy("data", g)
        del g["data/demo_0/states"]
    argv = [
        "generate",
        "libero",
        "--replay",
        str(nostates),
        "--out",
        str(tmp_path / "x.hdf5"),
        "--suite",
        SUITE,
        "--task",
        SCENE.name,
    ]
    assert cli_main(argv) == 2
    err = capsys.readouterr().err
    assert "no simulator states" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x.hdf5").exists()


# --- fixtures, workers, success ----------------------------------------------------------


def test_fixture_placement_is_seeded_and_restorable() -> None:
    """LIBERO samples fixture poses at reset, outside the init state: seeded here, and a
    demo's `model_file` restores them."""
    sim = LiberoSim(SimSpec(SUITE, KITCHEN.name))
    try:
        bodies = sim.fixture_bodies()
        assert bodies
        init = init_states(SUITE, KITCHEN.name)[0]

        def poses() -> np.ndarray:
            ids = [sim.model.body(b).id for b in bodies]
            return np.hstack([sim.model.body_pos[ids], sim.model.body_quat[ids]]).copy()

        sim.start(init, seed=1)
        a, xml = poses(), sim.env.sim.model.get_xml()
        sim.start(init, seed=2)
        assert not np.allclose(a, poses())  # the placement really is random
        sim.start(init, seed=1)
        assert np.array_equal(a, poses())
        sim.start(init, seed=2, fixtures=fixture_poses(xml, bodies))
        assert np.allclose(a, poses(), atol=1e-5)  # MJCF keeps 6 significant digits
    finally:
        sim.close()


def test_workers_do_not_change_results_and_random_scores_zero(tmp_path: Path) -> None:
    records, trajectories = [], []
    for workers in (0, 2):
        folder = tmp_path / f"w{workers}"
        folder.mkdir()
        res = evaluate(
            TrajectoryLogger(folder),
            KITCHEN.name,
            suite=SUITE,
            episodes=4,
            seed=5,
            workers=workers,
            max_steps=20,
        )
        records.append([json.dumps(r.__dict__) for r in res.episodes])
        trajectories.append({p.name: np.load(p) for p in sorted(folder.iterdir())})
        assert res.success_rate == 0.0 and [r.steps for r in res.episodes] == [20] * 4
    assert records[0] == records[1]
    assert trajectories[0].keys() == trajectories[1].keys() and len(trajectories[0]) == 4
    for name, traj in trajectories[0].items():
        assert np.array_equal(traj, trajectories[1][name]), name
    firsts = [traj[0] for traj in trajectories[0].values()]
    assert len({f.tobytes() for f in firsts}) == 4  # four different init states


def test_success_is_libero_predicate(monkeypatch: pytest.MonkeyPatch) -> None:
    """An init state whose goal already holds ends the episode at its first step."""
    import importlib

    from collage.envs.metaworld.policies import RandomPolicy

    evaluate_module = importlib.import_module("collage.envs.libero.evaluate")

    suite, task = "libero_goal", get_task("libero_goal", "turn_on_the_stove")
    sim = LiberoSim(SimSpec(suite, task.name))
    try:
        j = sim.model.joint("flat_stove_1_button").id
        adr = 1 + int(sim.model.jnt_qposadr[j])
    finally:
        sim.close()
    states = np.array(init_states(suite, task.name))
    states[:, adr] = 1.0  # the knob turned on: LIBERO's Turnon predicate holds
    monkeypatch.setattr(evaluate_module, "init_states", lambda *_: states)
    res = evaluate(
        RandomPolicy(0, action_dim=7), task.name, suite=suite, episodes=2, workers=0, settle_steps=0
    )
    assert res.success_rate == 1.0 and [r.steps for r in res.episodes] == [1, 1]


def test_evaluate_refuses_bad_arguments(tmp_path: Path) -> None:
    from collage.envs.metaworld.policies import RandomPolicy

    policy = RandomPolicy(0, action_dim=7)
    cases = [
        (dict(suite="libero_11"), "not a LIBERO suite"),
        (dict(suite=SUITE, episodes=0), "episodes"),
        (dict(suite=SUITE, max_steps=0), "max_steps"),
        (dict(suite=SUITE, image_orientation="upside-down"), "image_orientation"),
        (dict(suite=SUITE, video_path=tmp_path / "v.avi"), "video must end"),
    ]
    for kwargs, message in cases:
        with pytest.raises(UserError, match=message):
            evaluate(policy, SCENE.name, **kwargs)
    with pytest.raises(UserError, match="not a task of libero_10"):
        evaluate(policy, "no_such_task", suite=SUITE)


def test_collage_run_rolls_out_in_libero(recorded, tmp_path: Path) -> None:
    """[eval].env = "libero" through the stage graph: the target file is matched to its
    LIBERO task before any work, and the evaluate stage rolls the trained policy out from
    the official init states."""
    from collage.cli import main
    from collage.experiment.results import RunResults

    rec, sim = recorded
    prior = tmp_path / "prior"
    prior.mkdir()
    record_official(
        prior / "other_demo.hdf5",
        sim,
        init_states(SUITE, SCENE.name)[1],
        np.random.default_rng(5).uniform(-1.0, 1.0, size=(STEPS, 7)),
        seed=episode_seed(0, 1),
    )
    text = f"""
[run]
methods = ["bc"]
seeds = [0]
workers = 0
executor = "inline"
[data]
source = "files"
prior = ["{prior}"]
targets = ["{rec.path}"]
target_demos = 1
image_orientation = "{ORIENTATION}"
[policy.model]
obs_keys = ["ee_pos", "gripper_states"]
embed_dim = 16
num_heads = 2
num_layers = 1
lowdim_hidden = 16
frame_stack = 2
action_chunk = 2
[policy.train]
steps = 2
batch_size = 4
[eval]
env = "libero"
suite = "{SUITE}"
episodes = 2
max_steps = 4
settle_steps = 0
"""
    cfg = tmp_path / "exp.toml"
    cfg.write_text(text)
    assert main(["run", str(cfg), "--run-dir", str(tmp_path / "run"), "--no-report"]) == 0
    (record,) = RunResults.load(tmp_path / "run").evaluations
    assert record.episodes == 2 and record.success_rate == 0.0
    (doc,) = [
        json.loads(p.read_text())
        for p in (Path(os.environ["COLLAGE_CACHE"]) / "evaluate").glob("*/eval.json")
    ]
    assert doc["task"] == SCENE.name and [e["steps"] for e in doc["episodes"]] == [4, 4]
    # a target no LIBERO task matches stops before any work
    bad = tmp_path / "nothing_demo.hdf5"
    bad.write_bytes(rec.path.read_bytes())
    import h5py

    with h5py.File(bad, "r+") as f:  # another instruction than any libero_10 task's
        f["data"].attrs["problem_info"] = json.dumps({"language_instruction": "juggle"})
    cfg.write_text(text.replace(str(rec.path), str(bad)))
    assert main(["run", str(cfg), "--run-dir", str(tmp_path / "run2"), "--no-report"]) == 2
    assert not (tmp_path / "run2").exists()
