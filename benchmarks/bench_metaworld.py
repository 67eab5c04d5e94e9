"""Meta-World harness benchmark: generation speed, expert and random success rates.

    .venv/bin/python benchmarks/bench_metaworld.py [--episodes 50] [--workers 2]

1. Demo generation, one process, env and renderers built once (what a worker does):
   simulator steps per second without rendering and with RGB + depth + mask at 64² and
   128², expert rollouts on the 5 ML45 test tasks.
2. End to end `generate_demos` (workers, writing HDF5) at 64² on the ML45 test tasks.
3. The harness self-test: Meta-World's scripted experts through `evaluate` on the 5
   ML45 test tasks (goal: >= 90% each), a random policy on the same tasks (near 0).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from collage.envs.metaworld import (
    ML45_TEST,
    GenerateConfig,
    RandomPolicy,
    ScriptedExpertPolicy,
    demo_seed,
    evaluate,
    generate_demos,
    gl,
)


def rollout_speed(render: bool, size: int, seeds: int) -> dict[str, float]:
    from collage.envs.metaworld.generate import DemoJob, run_demo
    from collage.envs.metaworld.workers import WorkerCache

    cache = WorkerCache(gl.configure_process(render=True))
    steps, elapsed = 0, 0.0
    try:
        for task in ML45_TEST:
            for k in range(seeds + 1):
                job = DemoJob(task, k, demo_seed(0, k), "corner", size, render, 10, 500)
                t0 = time.perf_counter()
                result = run_demo(job, cache)
                if k == 0:
                    continue  # warm-up: env and renderer construction
                elapsed += time.perf_counter() - t0
                steps += result.steps
    finally:
        cache.close()
    return {"steps": steps, "seconds": round(elapsed, 2), "steps_per_s": round(steps / elapsed, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=50, help="expert episodes per task")
    ap.add_argument("--random-episodes", type=int, default=10)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seeds", type=int, default=3, help="rollouts per task per speed config")
    ap.add_argument("--json", type=Path, default=None, help="also write results here")
    args = ap.parse_args()
    results: dict[str, object] = {}

    speed = {
        "no-render": rollout_speed(False, 64, args.seeds),
        "render-64": rollout_speed(True, 64, args.seeds),
        "render-128": rollout_speed(True, 128, args.seeds),
    }
    results["rollout_speed_one_process"] = speed
    for name, s in speed.items():
        print(
            f"generation, 1 process, {name:>10}: {s['steps_per_s']:8.1f} steps/s "
            f"({s['steps']} steps)"
        )

    with tempfile.TemporaryDirectory() as tmp:
        for size in (64, 128):
            cfg = GenerateConfig(
                out=Path(tmp) / str(size),
                tasks=ML45_TEST,
                demos=2,
                image_size=size,
                workers=args.workers,
            )
            t0 = time.perf_counter()
            report = generate_demos(cfg)
            dt = time.perf_counter() - t0
            attempts = sum(report.attempts.values())
            results[f"generate_end_to_end_{size}"] = {
                "workers": args.workers,
                "steps": report.steps,
                "seconds": round(dt, 2),
                "steps_per_s": round(report.steps / dt, 1),
                "attempts": attempts,
            }
            print(
                f"generate_demos {size}², {args.workers} workers: {report.steps / dt:.1f} "
                f"kept steps/s ({report.steps} steps, {attempts} attempts, {dt:.1f} s, "
                "incl. worker start and writing)"
            )

    expert: dict[str, float] = {}
    for task in ML45_TEST:
        t0 = time.perf_counter()
        r = evaluate(
            ScriptedExpertPolicy(task), task, episodes=args.episodes, seed=0, workers=args.workers
        )
        expert[task] = r.success_rate
        print(
            f"expert {task:>12}: {r.success_rate:.2f} over {args.episodes} episodes "
            f"({time.perf_counter() - t0:.1f} s)"
        )
    results["expert_success"] = expert
    print(
        f"expert mean: {sum(expert.values()) / len(expert):.3f}; "
        f"all >= 0.9: {all(v >= 0.9 for v in expert.values())}"
    )

    rand: dict[str, float] = {}
    for task in ML45_TEST:
        r = evaluate(
            RandomPolicy(0), task, episodes=args.random_episodes, seed=0, workers=args.workers
        )
        rand[task] = r.success_rate
    results["random_success"] = rand
    print("random: " + ", ".join(f"{t} {v:.2f}" for t, v in rand.items()))
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
