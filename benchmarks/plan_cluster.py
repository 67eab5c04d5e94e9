"""Estimate the wall time of a config's stage graph on a Ray cluster of N GPU nodes.

Builds the real stage graph of the config (`collage run CONFIG --dry-run` shows the same
nodes: sharded embeddings, joins, every stage on the device the config gives it), gives
every node a duration and simulates the executor's scheduling (ready nodes by longest
remaining chain, packed by threads and GPUs) on N nodes.

Durations: a stage on the CPU takes the per-unit CPU cost measured by
benchmarks/bench_experiment.py (`--costs`, its --json output); a stage that holds a GPU
takes the GPU cost in `--gpu-costs` (a JSON file; benchmarks/gpu_costs_assumed.json is
ASSUMED, no GPU having been measured, and says so in every printout; a measured file in
the same format replaces it). Unit counts come from the config; the prior's size from
the config for Meta-World, and from `--prior-episodes`/`--demo-length` for a config that
reads files (e.g. configs/libero10.toml, whose paths are placeholders: the plan builds
the graph over stand-in datasets of that size, so nothing is read). Typical values: 3
segments per demo, `--rollout-steps` per rollout.

    .venv/bin/python benchmarks/bench_experiment.py --json costs.json
    .venv/bin/python benchmarks/plan_cluster.py configs/metaworld-ml45.toml \\
        --costs costs.json --nodes 1 8 32 [--gpu-costs benchmarks/gpu_costs_assumed.json] \\
        [--cpus-per-node 16] [--set TABLE.KEY=VALUE ...]
    .venv/bin/python benchmarks/plan_cluster.py configs/libero10.toml --costs costs.json \\
        --prior-episodes 4500 --demo-length 200 --rollout-steps 400 \\
        --rollout-s-per-step 0.29 --set 'features.shard_episodes=150'
"""

from __future__ import annotations

import argparse
import heapq
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

SEGMENTS_PER_DEMO = 3
HERE = Path(__file__).resolve().parent
JOIN_VECTOR_BYTES = 768 * 4  # a joined store's row (DINOv2's width), for the copy's cost


@dataclass
class Job:
    key: str
    kind: str
    seconds: float  # wall seconds on its resources
    threads: int
    gpus: float
    deps: list[str]


@dataclass(frozen=True)
class Sizes:
    """What the unit counts need: the prior's episodes, frames per demo, D_target's size,
    steps per rollout and the CPU cost of one rollout step."""

    prior_episodes: int
    demo_length: float
    target_demos: int
    rollout_steps: float
    rollout_s_per_step: float

    @property
    def prior_frames(self) -> float:
        return self.prior_episodes * self.demo_length


def durations(
    runner: Any, plan: Any, costs: dict[str, Any], gpu: dict[str, Any], sizes: Sizes
) -> list[Job]:
    """Every node of the plan with an estimated wall time on the device it holds (a CPU
    stage at its measured single-thread CPU time: its threads do not shorten it here)."""
    from collage.features.registry import encoder_class

    m = costs["measured"]
    cfg = runner.cfg
    mean_len = sizes.demo_length
    prior_frames = sizes.prior_frames

    def gpu_rate(encoder: str) -> float:
        if encoder not in gpu["embed_frames_per_s"]:
            unknown.add(f"{encoder} on a GPU")
        return gpu["embed_frames_per_s"].get(encoder, float("inf"))

    def cpu_cost(encoder: str) -> float:
        if encoder not in m["embed_s_per_frame"]:
            unknown.add(f"{encoder} on the CPU")
        return m["embed_s_per_frame"].get(encoder, 0.0)

    target_frames = sizes.target_demos * mean_len
    jobs = []
    unknown: set[str] = set()
    for node in plan.graph:
        s = node.stage
        kind = node.kind
        threads, gpus = node.resources.threads, node.resources.gpus
        if kind == "generate":
            frames = len(s.tasks) * s.demos * mean_len
            sec = frames * m["data_s_per_frame"] / max(1, s.workers)
        elif kind == "fit":
            epochs = int(s.options.get("epochs", 10))
            samples = min(prior_frames, int(s.options.get("max_train_frames", 4096)))
            on_gpu = gpu.get("fit_s_per_sample_epoch", {}).get(s.encoder)  # measured
            if gpus and on_gpu is not None:
                sec = epochs * samples * on_gpu
            else:
                sec = epochs * samples * m["fit_s_per_sample_epoch"].get(s.encoder, 0.01)
                if gpus:
                    sec /= gpu["fit_speedup"]
        elif kind == "embed" and encoder_class(s.family, s.encoder).per_episode:
            episodes = sizes.prior_episodes if node.label.task == "prior" else sizes.target_demos
            sec = episodes * (
                1 / gpu_rate(s.encoder) if gpus else cpu_cost(s.encoder)
            )  # per episode
        elif kind == "embed":
            if node.label.task != "prior":
                frames = target_frames
            elif s.episodes is not None:
                frames = (s.episodes[1] - s.episodes[0]) * mean_len
            else:
                frames = prior_frames
            frames *= max(1, len(s.cameras))
            sec = frames / gpu_rate(s.encoder) if gpus else frames * cpu_cost(s.encoder)
        elif kind == "join":
            sec = prior_frames * JOIN_VECTOR_BYTES / (costs.get("join_gb_per_s", 0.22) * 1e9)
        elif kind == "retrieve":
            if s.retrieval == "sdtw":
                queries = sizes.target_demos * SEGMENTS_PER_DEMO
                sec = queries * prior_frames * m["sdtw_s_per_query_per_prior_frame"]
                if gpus and "sdtw_s_per_query_per_prior_frame" in gpu:  # measured
                    sec = queries * prior_frames * gpu["sdtw_s_per_query_per_prior_frame"]
                elif gpus:
                    sec /= gpu["sdtw_speedup"]
            else:
                sec = 5.0
        elif kind == "reference":
            window = mean_len / SEGMENTS_PER_DEMO + 10
            steps = s.reference.epochs * (cfg.retrieval.k * window / s.reference.batch_size)
            sec = steps * (gpu["train_step_s"] if gpus else m["paper_policy_s_per_step"])
        elif kind == "train":
            sec = s.train.steps * (gpu["train_step_s"] if gpus else m["paper_policy_s_per_step"])
        elif kind == "evaluate":
            sec = s.episodes * sizes.rollout_steps * sizes.rollout_s_per_step / max(1, s.workers)
        else:  # segment, weigh, preview, data, combine
            sec = 2.0
        jobs.append(Job(node.key, kind, sec, threads, gpus, [d.key for _, d in node.inputs]))
    if unknown:
        print(f"NO COST for {', '.join(sorted(unknown))}: counted as free")
    return jobs


def stand_in_datasets(runner: Any, prior_episodes: int, length: int) -> None:
    """Give a files config's planner datasets of the asked size (nothing is read): the
    prior split evenly over its paths, each target `length` frames per demo."""
    from collage.data.episode import Dataset, Episode
    from collage.experiment.context import LiberoTarget

    cfg, ctx = runner.cfg, runner.ctx
    files = cfg.data.files

    def made(name: str, n: int) -> Dataset:
        zeros = np.zeros((length, 1), np.float32)
        eps = [
            Episode(
                key=f"{name}/{i}",
                instruction=name,
                actions=zeros,
                ee_pos=np.zeros((length, 3), np.float32),
                cameras={},
            )
            for i in range(n)
        ]
        return Dataset(eps, path=name, format="stand-in")

    per = -(-prior_episodes // len(ctx.prior))
    for i, src in enumerate(ctx.prior):  # the checks' datasets, by the entry they read
        ctx.opened[src.where] = made(f"prior{i}", min(per, prior_episodes - i * per))
    for src, task in zip(ctx.targets, cfg.target_tasks, strict=True):
        ctx.opened[src.where] = made(task, max(50, files.target_demos))
        ctx.libero[task] = LiberoTarget(task, task, 128)


def critical_path(jobs: list[Job]) -> list[Job]:
    """The longest dependency chain: no number of nodes makes the run shorter than it."""
    by_key = {j.key: j for j in jobs}
    best: dict[str, tuple[float, list[str]]] = {}
    for j in jobs:  # plan order is topological
        before = max((best[d] for d in j.deps), key=lambda b: b[0], default=(0.0, []))
        best[j.key] = (before[0] + j.seconds, [*before[1], j.key])
    _, chain = max(best.values(), key=lambda b: b[0])
    return [by_key[k] for k in chain]


def simulate(jobs: list[Job], nodes: int, cpus: int, gpus: int) -> dict[str, Any]:
    """List scheduling on `nodes` machines: ready jobs by longest remaining chain first."""
    by_key = {j.key: j for j in jobs}
    after: dict[str, list[str]] = {j.key: [] for j in jobs}
    for j in jobs:
        for d in j.deps:
            after[d].append(j.key)
    rank: dict[str, float] = {}
    for j in reversed(jobs):
        rank[j.key] = j.seconds + max((rank[k] for k in after[j.key]), default=0.0)
    waiting = {j.key: set(j.deps) for j in jobs}
    ready = [j.key for j in jobs if not j.deps]
    free = [[float(cpus), float(gpus)] for _ in range(nodes)]
    running: list[tuple[float, str, int]] = []
    now, busy_gpu = 0.0, 0.0
    finished = 0
    while finished < len(jobs):
        ready.sort(key=lambda k: -rank[k])
        started = True
        while started and ready:
            started = False
            for k in list(ready):
                j = by_key[k]
                need_c, need_g = min(j.threads, cpus), j.gpus
                host = next(
                    (i for i, f in enumerate(free) if f[0] >= need_c and f[1] >= need_g), None
                )
                if host is None:
                    continue
                free[host][0] -= need_c
                free[host][1] -= need_g
                busy_gpu += need_g * j.seconds
                heapq.heappush(running, (now + j.seconds, k, host))
                ready.remove(k)
                started = True
                break
        end, k, host = heapq.heappop(running)
        now = end
        j = by_key[k]
        free[host][0] += min(j.threads, cpus)
        free[host][1] += j.gpus
        finished += 1
        for d in after[k]:
            waiting[d].discard(k)
            if not waiting[d]:
                ready.append(d)
    return {
        "nodes": nodes,
        "wall_hours": now / 3600,
        "gpu_utilisation": busy_gpu / max(1e-9, now * nodes * gpus),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config")
    ap.add_argument("--costs", required=True, help="bench_experiment.py --json output")
    ap.add_argument(
        "--gpu-costs",
        default=str(HERE / "gpu_costs_assumed.json"),
        help="GPU costs (JSON; the default is ASSUMED, not measured)",
    )
    ap.add_argument("--nodes", type=int, nargs="+", default=[1, 8, 32])
    ap.add_argument("--cpus-per-node", type=int, default=16)
    ap.add_argument("--gpus-per-node", type=int, default=1)
    ap.add_argument(
        "--prior-episodes", type=int, help="the prior's episodes (default: the Meta-World config's)"
    )
    ap.add_argument(
        "--demo-length",
        type=float,
        help="frames per demo (default: the length bench_experiment measured)",
    )
    ap.add_argument(
        "--rollout-steps",
        type=float,
        default=300.0,
        help="mean steps per rollout (successes stop early)",
    )
    ap.add_argument(
        "--rollout-s-per-step",
        type=float,
        help="CPU s per rollout step (default: bench_experiment's Meta-World figure)",
    )
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="TABLE.KEY=VALUE",
        help="config overrides, as `collage run --set` (the run's own settings)",
    )
    ap.add_argument("--json", help="also write the figures here")
    args = ap.parse_args()

    from collage.experiment.config import load_config
    from collage.experiment.runner import Runner

    cfg = load_config(args.config, check_paths=False, overrides=('run.device="cuda"', *args.set))
    costs = json.loads(Path(args.costs).read_text())
    gpu = json.loads(Path(args.gpu_costs).read_text())
    measured = costs["measured"]
    runner = Runner(cfg, Path("/tmp/plan-cluster-unused"))
    mw = cfg.data.metaworld
    length = args.demo_length or measured["mean_demo_length"]
    if mw is not None:
        episodes = args.prior_episodes or (
            len(mw.prior_tasks) * mw.prior_demos + len(mw.target_tasks) * mw.control_demos
        )
    else:
        if not args.prior_episodes:
            raise SystemExit(
                f"{args.config} reads files: give --prior-episodes (and "
                "--demo-length) for the prior's size"
            )
        episodes = args.prior_episodes
        stand_in_datasets(runner, episodes, round(length))
    sizes = Sizes(
        episodes,
        length,
        cfg.target_demos,
        args.rollout_steps,
        args.rollout_s_per_step or measured["rollout_s_per_step"],
    )
    plan = runner.plan()
    jobs = durations(runner, plan, costs, gpu, sizes)
    total: dict[str, float] = {}
    gpu_hours: dict[str, float] = {}
    for j in jobs:
        total[j.kind] = total.get(j.kind, 0.0) + j.seconds * max(j.threads, 1) / 3600
        if j.gpus:
            gpu_hours[j.kind] = gpu_hours.get(j.kind, 0.0) + j.seconds * j.gpus / 3600
    rows = [simulate(jobs, n, args.cpus_per_node, args.gpus_per_node) for n in args.nodes]
    what = "MEASURED" if gpu.get("measured") else "ASSUMED"
    print(
        f"{len(jobs)} stages; prior {episodes} episodes x {length:.0f} frames; GPU costs "
        f"{what} ({args.gpu_costs}: step {gpu['train_step_s']} s); per node "
        f"{args.cpus_per_node} CPUs + {args.gpus_per_node} GPU"
    )
    print(
        "thread-hours held by stage (threads × wall): "
        + ", ".join(f"{k} {v:.1f}" for k, v in total.items())
    )
    print("GPU-hours by stage: " + ", ".join(f"{k} {v:.1f}" for k, v in gpu_hours.items()))
    for r in rows:
        print(
            f"{r['nodes']:>3} nodes: {r['wall_hours']:8.1f} h wall, GPU utilisation "
            f"{100 * r['gpu_utilisation']:.0f}%"
        )
    chain = critical_path(jobs)
    path = [{"stage": j.kind, "hours": j.seconds / 3600} for j in chain]
    print(
        f"critical path {sum(p['hours'] for p in path):.1f} h: "
        + " -> ".join(f"{p['stage']} {p['hours']:.2f} h" for p in path)
    )
    if args.json:
        Path(args.json).write_text(
            json.dumps(
                {
                    "gpu_costs": gpu,
                    "sizes": sizes.__dict__,
                    "thread_hours": total,
                    "gpu_hours": gpu_hours,
                    "runs": rows,
                    "critical_path": path,
                },
                indent=1,
            )
        )


if __name__ == "__main__":
    main()
