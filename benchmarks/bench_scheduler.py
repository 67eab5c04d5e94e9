"""Scheduling overhead per stage: empty stages through the inline, local and Ray executors.

Runs N independent empty stages (each writes one small file through the stage store) and
reports wall seconds per stage: the first stage (which pays for starting a worker) apart
from the steady state. Ray's own start-up (`ray.init`) is reported separately and not
counted. Goal (issue "Stages as data"): under 1 s per stage for local and ray.

    .venv/bin/python benchmarks/bench_scheduler.py [--stages 40] [--cpus 2] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from _noop_stage import Noop  # noqa: E402
from collage.experiment.executors import make_backend, run_graph  # noqa: E402
from collage.experiment.graph import Graph  # noqa: E402
from collage.experiment.store import StageStore  # noqa: E402


def measure(executor: str, n: int, cpus: int, root: Path) -> dict[str, Any]:
    g = Graph()
    for i in range(n):
        g.add(Noop(i))
    done: list[float] = []
    t0 = time.perf_counter()
    backend = make_backend(executor, cpus=cpus, ray_address="")
    setup = time.perf_counter() - t0
    t0 = time.perf_counter()
    run_graph(
        g,
        StageStore(root / executor),
        backend,
        on_event=lambda e: done.append(time.perf_counter()) if e.status == "done" else None,
    )
    total = time.perf_counter() - t0
    first = done[0] - t0
    steady = (done[-1] - done[0]) / max(1, len(done) - 1)
    return {
        "executor": executor,
        "stages": n,
        "cpus": cpus,
        "backend_setup_s": setup,
        "first_stage_s": first,
        "per_stage_s": steady,
        "total_s": total,
        # with cpus stages in flight, one stage's own latency is about cpus x the gap
        "latency_per_stage_s": steady * min(cpus, n),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--stages", type=int, default=40)
    ap.add_argument("--cpus", type=int, default=2)
    ap.add_argument("--json", help="also write the figures here")
    args = ap.parse_args()
    root = Path(tempfile.mkdtemp(prefix="bench-sched-"))
    rows = [
        measure("inline", args.stages, args.cpus, root),
        measure("local", args.stages, args.cpus, root),
    ]
    try:
        import ray
    except ImportError:
        print("ray not installed: skipping the ray executor (pip install -e '.[ray]')")
    else:
        t0 = time.perf_counter()
        ray.init(
            num_cpus=args.cpus,
            include_dashboard=False,
            log_to_driver=False,
            runtime_env={"env_vars": {"PYTHONPATH": os.pathsep.join([str(HERE), *sys.path])}},
        )
        init = time.perf_counter() - t0
        try:
            row = measure("ray", args.stages, args.cpus, root)
        finally:
            ray.shutdown()
        rows.append({**row, "ray_init_s": init})
    for r in rows:
        print(
            f"{r['executor']:<7} first stage {r['first_stage_s']:.3f} s, then "
            f"{r['per_stage_s'] * 1e3:.1f} ms per stage ({r['latency_per_stage_s'] * 1e3:.1f}"
            f" ms latency with {r['cpus']} in flight); {r['stages']} stages in "
            f"{r['total_s']:.2f} s"
            + (f"; ray.init {r['ray_init_s']:.1f} s" if "ray_init_s" in r else "")
        )
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
