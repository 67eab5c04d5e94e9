"""Benchmark: what the statistics cost on each save of results.json.

The runner saves results.json after every evaluation stage (a partial report is possible
at any time) and `RunResults.save` recomputes `collage.experiment.stats` each time, so its
cost is paid once per evaluation. Builds a synthetic run the size of the ML45 CPU tier
(5 tasks × 10 methods × 3 seeds × 50 rollouts, COLLAGE weights over 4 modalities) and
times `compute_statistics` (10,000 bootstrap resamples per comparison), `save` and `load`.

Goal: well under a second per save, against evaluation stages of minutes.

    .venv/bin/python benchmarks/bench_stats.py [--episodes 50] [--repeat 5]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

TASKS = ("bin-picking", "box-close", "door-lock", "door-unlock", "hand-insert")
METHODS = ("bc", "mt", "br", "fr", "visual", "motion", "shape", "language", "na-fusion", "collage")


def synthetic(episodes: int, seeds: int = 3):  # -> RunResults
    from collage.experiment.results import EvalRecord, RunResults, TaskWeights

    rng = np.random.default_rng(0)
    evals = []
    for t in TASKS:
        for m in METHODS:
            p = rng.uniform(0.1, 0.9)
            for s in range(seeds):
                ok = tuple(bool(x) for x in rng.random(episodes) < p)
                starts = tuple(10**9 + e for e in range(episodes))
                evals.append(EvalRecord(t, m, s, sum(ok) / episodes, episodes, ok, starts))
    weights = [
        TaskWeights(
            t,
            0,
            dict(
                zip(
                    ("visual", "motion", "shape", "language"),
                    map(float, rng.dirichlet([1.0] * 4)),
                    strict=True,
                )
            ),
        )
        for t in TASKS
    ]
    return RunResults(
        "bench",
        "",
        {},
        {},
        list(TASKS),
        list(METHODS),
        list(range(seeds)),
        evaluations=evals,
        weights=weights,
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()

    from collage.experiment.results import RunResults
    from collage.experiment.stats import compute_statistics

    results = synthetic(args.episodes)
    compute_statistics(results)  # imports, first-call costs
    times = {"compute_statistics": [], "save": [], "load": []}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            compute_statistics(results)
            times["compute_statistics"].append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            results.save(Path(tmp))
            times["save"].append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            RunResults.load(tmp)
            times["load"].append(time.perf_counter() - t0)
        size = (Path(tmp) / "results.json").stat().st_size
    print(
        f"{len(TASKS)} tasks x {len(METHODS)} methods x 3 seeds x {args.episodes} rollouts; "
        f"results.json {size / 1e3:.0f} kB"
    )
    for name, ts in times.items():
        print(
            f"{name:20s} median {1e3 * float(np.median(ts)):7.1f} ms  "
            f"(min {1e3 * min(ts):.1f}, max {1e3 * max(ts):.1f}, {args.repeat} runs)"
        )


if __name__ == "__main__":
    main()
