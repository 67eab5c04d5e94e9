"""Estimate the wall time of a config's stage graph on a Ray cluster of N GPU nodes.

Builds the real stage graph of the config (`collage run CONFIG --dry-run` shows the same
nodes), gives every node a duration from per-unit costs measured by
benchmarks/bench_experiment.py (`--costs`, its --json output) and from an ASSUMED GPU cost
per policy training step (`--gpu-step-s`; no GPU has been measured yet), and simulates the
executor's scheduling (ready nodes by longest remaining chain, packed by threads and GPUs)
on N nodes. It is an estimate: unit counts use the typical demo length the cost file
measured, 3 segments per demo and 300 steps per rollout.

    .venv/bin/python benchmarks/bench_experiment.py --json costs.json
    .venv/bin/python benchmarks/plan_cluster.py configs/metaworld-ml45.toml \\
        --costs costs.json --nodes 1 8 32 [--gpu-step-s 0.04] [--cpus-per-node 16] \\
        [--set TABLE.KEY=VALUE ...]
"""

from __future__ import annotations

import argparse
import heapq
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

SEGMENTS_PER_DEMO = 3
MEAN_ROLLOUT_STEPS = 300


@dataclass
class Job:
    key: str
    kind: str
    seconds: float  # wall seconds on its resources
    threads: int
    gpus: float
    deps: list[str]


def durations(runner: Any, plan: Any, costs: dict[str, Any], gpu_step: float) -> list[Job]:
    """Every node of the plan with an estimated wall time."""
    m = costs["measured"]
    cfg = runner.cfg
    mw = cfg.data.metaworld
    mean_len = m["mean_demo_length"]
    prior_frames = len(mw.prior_tasks) * mw.prior_demos * mean_len
    target_frames = mw.target_demos * mean_len
    jobs = []
    for node in plan.graph:
        s = node.stage
        kind = node.kind
        threads, gpus = node.resources.threads, node.resources.gpus
        if kind == "generate":
            frames = len(s.tasks) * s.demos * mean_len
            sec = frames * m["data_s_per_frame"] / max(1, s.workers)
        elif kind == "fit":
            epochs = int(s.options.get("epochs", 10))
            sec = epochs * min(prior_frames, 4096) * m["fit_s_per_sample_epoch"].get(s.encoder,
                                                                                   0.01)
        elif kind == "embed":
            frames = prior_frames if node.label.task == "prior" else target_frames
            sec = frames * m["embed_s_per_frame"].get(s.encoder, 0.0)
        elif kind == "retrieve":
            if s.retrieval == "sdtw":
                queries = mw.target_demos * SEGMENTS_PER_DEMO
                sec = queries * prior_frames * m["sdtw_s_per_query_per_prior_frame"]
            else:
                sec = 5.0
        elif kind == "reference":
            window = mean_len / SEGMENTS_PER_DEMO + 10
            steps = s.reference.epochs * (cfg.retrieval.k * window / s.reference.batch_size)
            sec = steps * (gpu_step if gpus else m["paper_policy_s_per_step"])
        elif kind == "train":
            sec = s.train.steps * (gpu_step if gpus else m["paper_policy_s_per_step"])
        elif kind == "evaluate":
            sec = s.episodes * MEAN_ROLLOUT_STEPS * m["rollout_s_per_step"] / max(1, s.workers)
        else:  # segment, weigh, preview
            sec = 2.0
        jobs.append(Job(node.key, kind, sec, threads, gpus, [d.key for _, d in node.inputs]))
    return jobs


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
                host = next((i for i, f in enumerate(free)
                             if f[0] >= need_c and f[1] >= need_g), None)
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
    return {"nodes": nodes, "wall_hours": now / 3600,
            "gpu_utilisation": busy_gpu / max(1e-9, now * nodes * gpus)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config")
    ap.add_argument("--costs", required=True, help="bench_experiment.py --json output")
    ap.add_argument("--nodes", type=int, nargs="+", default=[1, 8, 32])
    ap.add_argument("--cpus-per-node", type=int, default=16)
    ap.add_argument("--gpus-per-node", type=int, default=1)
    ap.add_argument("--gpu-step-s", type=float, default=0.04,
                    help="ASSUMED seconds per paper-size training step on one GPU")
    ap.add_argument("--set", action="append", default=[], metavar="TABLE.KEY=VALUE",
                    help="config overrides, as `collage run --set` (the run's own settings)")
    ap.add_argument("--json", help="also write the figures here")
    args = ap.parse_args()

    from collage.experiment.config import load_config
    from collage.experiment.runner import Runner

    cfg = load_config(args.config, overrides=('run.device="cuda"', *args.set))
    runner = Runner(cfg, Path("/tmp/plan-cluster-unused"))
    plan = runner.plan()
    costs = json.loads(Path(args.costs).read_text())
    jobs = durations(runner, plan, costs, args.gpu_step_s)
    total = {}
    for j in jobs:
        total[j.kind] = total.get(j.kind, 0.0) + j.seconds * max(j.threads, 1) / 3600
    rows = [simulate(jobs, n, args.cpus_per_node, args.gpus_per_node) for n in args.nodes]
    print(f"{len(jobs)} stages; assumed GPU step {args.gpu_step_s} s; per-node "
          f"{args.cpus_per_node} CPUs + {args.gpus_per_node} GPU")
    print("thread-hours held by stage (threads × wall): "
          + ", ".join(f"{k} {v:.1f}" for k, v in total.items()))
    for r in rows:
        print(f"{r['nodes']:>3} nodes: {r['wall_hours']:8.1f} h wall, GPU utilisation "
              f"{100 * r['gpu_utilisation']:.0f}%")
    chain = critical_path(jobs)
    path = [{"stage": j.kind, "hours": j.seconds / 3600} for j in chain]
    print(f"critical path {sum(p['hours'] for p in path):.1f} h: "
          + " -> ".join(f"{p['stage']} {p['hours']:.1f} h" for p in path))
    if args.json:
        Path(args.json).write_text(json.dumps({"assumed_gpu_step_s": args.gpu_step_s,
                                               "thread_hours": total, "runs": rows,
                                               "critical_path": path}, indent=1))


if __name__ == "__main__":
    main()
