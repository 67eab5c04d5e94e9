"""Record an episode into LIBERO's own HDF5 layout, as LIBERO's `create_dataset.py` writes it.

The layout (LIBERO's scripts/create_dataset.py): `data.attrs` env_name, problem_info
(JSON: problem_name, domain_name, language_instruction), macros_image_convention,
bddl_file_name, bddl_file_content, env_args (JSON), num_demos, total; per demo
`obs/{gripper_states, joint_states, ee_states, ee_pos, ee_ori, agentview_rgb,
eye_in_hand_rgb}`, `actions`, `states`, `robot_states`, `rewards`, `dones`, attrs
num_samples, model_file, init_state. Row t holds the observation robosuite returns from
`env.step(actions[t])` and `states[t]`, the simulator state that step started from; the
frames are robosuite's as returned (OpenGL convention: rows bottom first).

The tests and the benchmark use it to make files in exactly the layout users bring,
where no LIBERO dataset can be downloaded; it records scripted actions, it is not a
demonstration collector.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from collage.atomic import atomic_file


@dataclass
class Recording:
    path: Path
    actions: np.ndarray  # [T, 7]
    states: np.ndarray  # [T, S]: the state each action started from
    final_state: np.ndarray  # [S]: after the last action
    init_state: np.ndarray


def record_official(
    path: Path, sim: Any, init_state: np.ndarray, actions: np.ndarray, *, seed: int = 0
) -> Recording:
    """Run `actions` from `init_state` (clean start with fixture placement `seed`, no settle
    steps) and write the demo to `path` (a new file, written atomically).

    Like LIBERO's data collection (robosuite's DataCollectionWrapper reloads each episode
    from the MJCF it saves), the episode runs in the scene `model_file` describes: the
    fixture poses as that XML writes them (6 significant digits). (One pass that writes
    LIBERO's layout attribute by attribute, in its order: long, not branched.)
    """
    import h5py
    import robosuite.macros as macros
    import robosuite.utils.transform_utils as T

    from collage.envs.libero.sim import fixture_poses

    sim.start(init_state, seed=seed)
    model_xml = sim.env.sim.model.get_xml()
    sim.start(init_state, fixtures=fixture_poses(model_xml, sim.fixture_bodies()))
    states, rows = [], []
    for a in actions:
        states.append(sim.get_state())
        raw, _ = sim.step(a)
        rows.append(raw)
    final = sim.get_state()
    env = sim.env
    task = sim.task
    ee = np.stack(
        [np.hstack((r["robot0_eef_pos"], T.quat2axisangle(r["robot0_eef_quat"]))) for r in rows]
    )
    t = len(rows)
    problem = env.env.parsed_problem
    problem_info = {
        "problem_name": problem["problem_name"],
        "domain_name": "robosuite",
        "language_instruction": " ".join(problem["language_instruction"]),
    }
    with atomic_file(path) as tmp, h5py.File(tmp, "w") as f:
        grp = f.create_group("data")
        grp.attrs["env_name"] = type(env.env).__name__
        grp.attrs["problem_info"] = json.dumps(problem_info)
        grp.attrs["macros_image_convention"] = macros.IMAGE_CONVENTION
        grp.attrs["bddl_file_name"] = str(task.bddl_file)
        grp.attrs["bddl_file_content"] = task.bddl_file.read_text()
        grp.attrs["env_args"] = json.dumps(
            {
                "type": 1,
                "env_name": type(env.env).__name__,
                "problem_name": problem["problem_name"],
                "bddl_file": str(task.bddl_file),
                "env_kwargs": {"camera_heights": sim.spec.height, "camera_widths": sim.spec.width},
            }
        )
        demo = grp.create_group("demo_0")
        obs = demo.create_group("obs")
        obs.create_dataset(
            "gripper_states", data=np.stack([r["robot0_gripper_qpos"] for r in rows])
        )
        obs.create_dataset("joint_states", data=np.stack([r["robot0_joint_pos"] for r in rows]))
        obs.create_dataset("ee_states", data=ee)
        obs.create_dataset("ee_pos", data=ee[:, :3])
        obs.create_dataset("ee_ori", data=ee[:, 3:])
        obs.create_dataset("agentview_rgb", data=np.stack([r["agentview_image"] for r in rows]))
        obs.create_dataset(
            "eye_in_hand_rgb", data=np.stack([r["robot0_eye_in_hand_image"] for r in rows])
        )
        demo.create_dataset("actions", data=np.asarray(actions, dtype=np.float64))
        demo.create_dataset("states", data=np.stack(states))
        demo.create_dataset(
            "robot_states", data=np.stack([env.env.get_robot_state_vector(r) for r in rows])
        )
        rewards = np.zeros(t, np.uint8)
        rewards[-1] = 1
        demo.create_dataset("rewards", data=rewards)
        demo.create_dataset("dones", data=rewards.copy())
        demo.attrs["num_samples"] = t
        demo.attrs["model_file"] = model_xml
        demo.attrs["init_state"] = states[0]
        grp.attrs["num_demos"] = 1
        grp.attrs["total"] = t
    return Recording(path, np.asarray(actions), np.stack(states), final, np.asarray(init_state))
