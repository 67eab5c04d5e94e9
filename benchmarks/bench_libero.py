"""LIBERO harness benchmark: rollout and replay speed, renderer options, LIBERO-10 eval cost.

    .venv/bin/python benchmarks/bench_libero.py [--steps 60] [--json OUT]

1. Rollout steps/s in one process (what a worker does; env built once, warm-up not
   counted): physics only, the agentview camera, agentview + eye_in_hand (what
   configs/libero10.toml's policy reads), all 128²; per-episode reset: LIBERO's default
   hard reset (model rebuilt) against the harness's soft reset + clean start.
2. Renderer options at one state: ms per 128² agentview frame and whether the pixels
   equal the default's (shadows off, reflections off, no multisampling).
3. `evaluate` end to end with 2 workers (a random policy reading both cameras), with
   Mesa's default llvmpipe threads (one per core) and with one per worker (what the
   workers set unless LP_NUM_THREADS is given).
4. Replay-render frames/s of `generate libero --replay` (RGB + depth + mask, both
   cameras), on a file recorded here in LIBERO's layout.
5. The paper-size policy's CPU per rollout step (libero10.toml's inputs, 128² frames;
   trained 2 steps, only its cost matters), added to the simulator's step with both
   cameras: the CPU time of the paper's LIBERO-10 evaluation, 10 tasks x 50 episodes x
   11 methods x 3 seeds, at most 520 policy steps (+10 settle steps) each.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from collage.envs import gl

SUITE = "libero_10"
TASKS, EPISODES, METHODS, SEEDS = 10, 50, 11, 3  # configs/libero10.toml
OBS_KEYS = ("ee_pos", "gripper_states", "joint_states")
CAMERAS = ("agentview", "eye_in_hand")


class TimedPolicy:
    """A policy wrapper that adds up the CPU time of its calls (in this process)."""

    def __init__(self, policy: Any) -> None:
        self.policy = policy
        self.cameras = tuple(policy.cameras)
        self.times: list[float] = []

    def reset(self) -> None:
        self.policy.reset()

    def __call__(self, history: Any, instruction: str) -> np.ndarray:
        t0 = time.process_time()
        out = self.policy(history, instruction)
        self.times.append(time.process_time() - t0)
        return out


class RandomCameraPolicy:
    """Uniform random actions; reads both cameras, so the harness renders them."""

    cameras = CAMERAS

    def reset(self) -> None:
        self._rng = np.random.default_rng(int(np.random.randint(2**31)))

    def __call__(self, history: Any, instruction: str) -> np.ndarray:
        return self._rng.uniform(-1.0, 1.0, size=7)


def _clock() -> tuple[float, float]:
    return time.perf_counter(), time.process_time()


def rollout_speed(task: str, cameras: tuple[str, ...], steps: int) -> dict[str, float]:
    from collage.envs.libero import init_states
    from collage.envs.libero.sim import LiberoSim, SimSpec

    w0, _ = _clock()
    sim = LiberoSim(SimSpec(SUITE, task, cameras, 128, 128, render=bool(cameras)))
    build = time.perf_counter() - w0
    try:
        init = init_states(SUITE, task)[0]
        acts = np.random.default_rng(0).uniform(-1, 1, size=(steps + 5, 7))
        sim.start(init)
        for a in acts[:5]:  # warm-up
            sim.step(a)
        w0, c0 = _clock()
        for a in acts[5:]:
            sim.step(a)
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        w0, c0 = _clock()
        for _ in range(3):
            sim.start(init, seed=1)
        reset_cpu = (time.process_time() - c0) / 3
        reset_wall = (time.perf_counter() - w0) / 3
    finally:
        sim.close()
    return {
        "steps_per_s": round(steps / wall, 2),
        "cpu_ms_per_step": round(1e3 * cpu / steps, 1),
        "build_s": round(build, 1),
        "reset_wall_s": round(reset_wall, 3),
        "reset_cpu_s": round(reset_cpu, 3),
    }


def hard_reset_cost(task: str) -> dict[str, float]:
    """LIBERO's own env as its evaluations build it (hard reset: the model is rebuilt)."""
    from collage.envs.libero import get_task
    from collage.envs.libero.install import configure

    configure()
    from libero.libero.envs import OffScreenRenderEnv

    env = OffScreenRenderEnv(
        bddl_file_name=str(get_task(SUITE, task).bddl_file), camera_heights=128, camera_widths=128
    )
    try:
        env.reset()
        w0, c0 = _clock()
        for _ in range(3):
            env.reset()
        return {
            "reset_wall_s": round((time.perf_counter() - w0) / 3, 2),
            "reset_cpu_s": round((time.process_time() - c0) / 3, 2),
        }
    finally:
        env.close()


def renderer_options(task: str, renders: int) -> dict[str, dict[str, Any]]:
    import mujoco

    from collage.envs.libero import init_states
    from collage.envs.libero.sim import LiberoSim, SimSpec

    sim = LiberoSim(SimSpec(SUITE, task, ("agentview",), 128, 128, render=True))
    out: dict[str, dict[str, Any]] = {}
    try:
        sim.start(init_states(SUITE, task)[0])
        ctx = sim.env.sim._render_context_offscreen
        m = sim.model
        out["lights"] = {
            "count": int(m.nlight),
            "casting_shadows": int(np.count_nonzero(m.light_castshadow)),
        }
        flags = mujoco.mjtRndFlag

        def frames() -> tuple[np.ndarray, float]:
            sim.env.sim.render(128, 128, camera_name="agentview")
            t0 = time.process_time()
            img = None
            for _ in range(renders):
                img = sim.env.sim.render(128, 128, camera_name="agentview")
            return np.asarray(img), 1e3 * (time.process_time() - t0) / renders

        def rebuild(offsamples: int) -> None:
            m.vis.quality.offsamples = offsamples
            ctx.con.free()
            ctx._set_mujoco_context_and_buffers()

        ref, ms = frames()
        out["default"] = {"cpu_ms_per_frame": round(ms, 1), "pixels_equal": True}
        for name, flag in (
            ("no shadows", flags.mjRND_SHADOW),
            ("no reflections", flags.mjRND_REFLECTION),
        ):
            ctx.scn.flags[flag] = 0
            img, ms = frames()
            ctx.scn.flags[flag] = 1
            out[name] = {
                "cpu_ms_per_frame": round(ms, 1),
                "pixels_equal": bool(np.array_equal(img, ref)),
            }
        saved = int(m.vis.quality.offsamples)
        rebuild(0)
        img, ms = frames()
        differ = float(np.any(img != ref, axis=-1).mean())
        out["no multisampling"] = {
            "cpu_ms_per_frame": round(ms, 1),
            "pixels_equal": False,
            "pixels_differing": round(differ, 4),
            "mean_abs_diff": round(float(np.abs(img.astype(int) - ref.astype(int)).mean()), 3),
        }
        rebuild(saved)
    finally:
        sim.close()
    return out


def two_workers(task: str, steps: int, lp_threads: str | None) -> dict[str, float]:
    from collage.envs.libero import evaluate

    old = os.environ.get("LP_NUM_THREADS")
    if lp_threads is None:
        os.environ.pop("LP_NUM_THREADS", None)
    else:
        os.environ["LP_NUM_THREADS"] = lp_threads
    try:
        t0 = time.perf_counter()
        res = evaluate(
            RandomCameraPolicy(), task, suite=SUITE, episodes=4, workers=2, max_steps=steps
        )
        wall = time.perf_counter() - t0
    finally:
        if old is None:
            os.environ.pop("LP_NUM_THREADS", None)
        else:
            os.environ["LP_NUM_THREADS"] = old
    total = sum(r.steps for r in res.episodes) + 10 * len(res.episodes)  # + settle steps
    return {
        "steps": total,
        "wall_s": round(wall, 1),
        "steps_per_s": round(total / wall, 2),
        "steps_per_s_per_worker": round(total / wall / 2, 2),
    }


def replay_speed(task: str, path: Path, steps: int) -> dict[str, float]:
    from collage.envs.libero import init_states
    from collage.envs.libero.record import record_official
    from collage.envs.libero.replay import ReplayJob, replay_file
    from collage.envs.libero.sim import LiberoCache, LiberoSim, SimSpec

    sim = LiberoSim(
        SimSpec(SUITE, task, ("agentview", "robot0_eye_in_hand"), 128, 128, render=True)
    )
    try:
        acts = np.random.default_rng(1).uniform(-1, 1, size=(steps, 7))
        record_official(path, sim, init_states(SUITE, task)[0], acts)
    finally:
        sim.close()
    cache = LiberoCache(gl.configure_process(render=True))
    try:
        cold = replay_file(ReplayJob(path, path.with_name("cold.hdf5")), cache)
        c0 = time.process_time()
        warm = replay_file(ReplayJob(path, path.with_name("warm.hdf5")), cache)
        cpu = time.process_time() - c0
    finally:
        cache.close()
    return {
        "frames": warm.frames,
        "frames_per_s": round(warm.frames / warm.seconds, 2),
        "cpu_ms_per_frame": round(1e3 * cpu / warm.frames, 1),
        "first_file_s_incl_env_build": round(cold.seconds, 1),
        "rgb_equal": warm.rgb_equal,
    }


def paper_policy_step(task: str, path: Path, steps: int) -> dict[str, float]:
    from collage.data import ReaderOptions, open_dataset
    from collage.envs.libero import evaluate
    from collage.policy.config import (
        OptimConfig,
        TrainConfig,
        TrainDataConfig,
        TrainRunConfig,
        model_profile,
    )
    from collage.policy.rollout import load_policy
    from collage.policy.train import train_final

    ds = open_dataset(path, ReaderOptions(image_orientation="rotate-180"))
    model = model_profile("paper", obs_keys=OBS_KEYS, cameras=CAMERAS, image_size=128)
    run = TrainRunConfig(
        out=str(path.parent / "policy"),
        profile="paper",
        data=TrainDataConfig(mode="target", target="t"),
        model=model,
        optim=OptimConfig(),
        train=TrainConfig(steps=2, batch_size=8),
    )
    import torch

    torch.set_num_threads(1)  # as in evaluate's worker processes
    policy = TimedPolicy(load_policy(train_final(run, ds, progress=False)))
    res = evaluate(
        policy,
        task,
        suite=SUITE,
        episodes=1,
        workers=0,
        max_steps=steps,
        image_orientation="rotate-180",
        settle_steps=0,
    )
    n = res.episodes[0].steps
    later = policy.times[1:]  # the first call also builds the model
    per_call = float(np.median(later)) if later else policy.times[0]
    return {
        "steps": n,
        "calls": len(policy.times),
        "policy_cpu_ms_per_call": round(1e3 * per_call, 1),
        "policy_cpu_ms_per_step": round(1e3 * per_call * len(policy.times) / n, 1),
        "action_chunk": model.action_chunk,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=60, help="steps per speed measurement")
    ap.add_argument("--task", type=int, default=0, help="libero_10 task index")
    ap.add_argument("--json", type=Path, default=None, help="also write results here")
    args = ap.parse_args()
    gl.configure_process(render=True)
    from collage.envs.libero import require, suite_tasks

    require()
    task = suite_tasks(SUITE)[args.task].name
    results: dict[str, Any] = {"task": task}

    speed = {
        "physics only": rollout_speed(task, (), args.steps),
        "agentview": rollout_speed(task, ("agentview",), args.steps),
        "agentview + eye_in_hand": rollout_speed(
            task, ("agentview", "robot0_eye_in_hand"), args.steps
        ),
    }
    results["rollout_one_process"] = speed
    for name, s in speed.items():
        print(
            f"rollout, 1 process, {name:>24}: {s['steps_per_s']:6.2f} steps/s wall, "
            f"{s['cpu_ms_per_step']:6.1f} ms CPU/step (env build {s['build_s']} s)"
        )
    hard = hard_reset_cost(task)
    results["episode_reset"] = {
        "libero_hard_reset": hard,
        "harness_soft_reset": speed["physics only"]["reset_wall_s"],
    }
    print(
        f"episode reset: LIBERO's hard reset {hard['reset_wall_s']} s wall; harness soft "
        f"reset + clean start {speed['physics only']['reset_wall_s']} s"
    )

    opts = renderer_options(task, 20)
    results["renderer_options"] = opts
    print(
        f"renderer: {opts['lights']['count']} lights, "
        f"{opts['lights']['casting_shadows']} casting shadows"
    )
    for name, o in opts.items():
        if name != "lights":
            extra = (
                ""
                if o["pixels_equal"]
                else (
                    f" ({100 * o['pixels_differing']:.1f}% of pixels differ, mean abs diff "
                    f"{o['mean_abs_diff']})"
                )
            )
            print(
                f"  {name:>16}: {o['cpu_ms_per_frame']:6.1f} ms CPU/frame, pixels equal to "
                f"default: {o['pixels_equal']}{extra}"
            )

    cores = str(os.cpu_count() or 1)
    workers = {
        f"Mesa's default, LP_NUM_THREADS={cores}": two_workers(task, args.steps, cores),
        "LP_NUM_THREADS=1 (the workers' default)": two_workers(task, args.steps, None),
    }
    results["evaluate_2_workers"] = workers
    for name, w in workers.items():
        print(
            f"evaluate, 2 workers, both cameras, {name}: {w['steps_per_s']} steps/s "
            f"({w['steps_per_s_per_worker']} per worker; {w['steps']} steps in "
            f"{w['wall_s']} s incl. worker start and env builds)"
        )

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / f"{task}_demo.hdf5"
        rep = replay_speed(task, path, args.steps)
        results["replay"] = rep
        print(
            f"replay (generate libero --replay), 1 process, 2 cameras RGB+depth+mask: "
            f"{rep['frames_per_s']} frames/s, {rep['cpu_ms_per_frame']} ms CPU/frame "
            f"(first file incl. env build {rep['first_file_s_incl_env_build']} s; replayed "
            f"RGB equal on {100 * rep['rgb_equal']:.2f}% of pixels)"
        )
        pol = paper_policy_step(task, path, args.steps)
        results["paper_policy_rollout"] = pol
    sim_ms = speed["agentview + eye_in_hand"]["cpu_ms_per_step"]
    step_s = (sim_ms + pol["policy_cpu_ms_per_step"]) / 1e3
    episodes = TASKS * EPISODES * METHODS * SEEDS
    upper = episodes * (520 + 10) * step_s / 3600
    results["libero10_eval_estimate"] = {
        "episodes": episodes,
        "cpu_s_per_step": step_s,
        "cpu_hours_all_520_steps": round(upper, 1),
        "cpu_hours_per_100_mean_steps": round(episodes * 100 * step_s / 3600, 1),
    }
    print(
        f"paper-size policy (libero10.toml inputs, 1 torch thread): "
        f"{pol['policy_cpu_ms_per_call']} ms CPU per call (median), "
        f"{pol['policy_cpu_ms_per_step']} ms per step ({pol['calls']} calls for "
        f"{pol['steps']} steps, action chunk {pol['action_chunk']}); a rollout step = "
        f"{sim_ms} ms simulator and both cameras + that"
    )
    print(
        f"LIBERO-10 evaluation ({TASKS} tasks x {EPISODES} episodes x {METHODS} methods x "
        f"{SEEDS} seeds = {episodes} episodes, {1e3 * step_s:.0f} ms CPU/step): <= "
        f"{upper:.0f} CPU hours if every episode runs 520 (+10) steps; "
        f"{episodes * 100 * step_s / 3600:.0f} CPU hours per 100 mean steps"
    )
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
