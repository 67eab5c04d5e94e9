"""Benchmark: what the statistics cost on each save of results.json.

The runner saves results.json after every evaluation stage (a partial report is possible
at any time) and `RunResults.save` recomputes `collage.experiment.stats` each time, so its
cost is paid once per evaluation. Builds a synthetic run the size of the ML45 CPU tier
(5 tasks × 10 methods × 3 seeds × 50 rollouts, COLLAGE weights over 4 modalities) and
times `compute_statistics` (10,000 bootstrap resamples per comparison), `save` and `load`.

Since statistics version 2 (two intervals per comparison, two references, learning
curves) comparisons and cells whose records did not change are looked up (stats._MEMO),
so two costs are timed: "fresh" (the memo cleared: `collage report` of an older file) and
"one record changed" (what each save during a run pays: one evaluation more, here of a
method that is not a reference, and of BC, the worst case). `--curve-steps 2` adds two
snapshot steps per policy (`[eval].at_steps`), each with `--curve-episodes` rollouts.

Goal: well under a second per save, against evaluation stages of minutes.

    .venv/bin/python benchmarks/bench_stats.py [--episodes 50] [--repeat 5]
        [--curve-steps 2 --curve-episodes 20]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

TASKS = ("bin-picking", "box-close", "door-lock", "door-unlock", "hand-insert")
METHODS = ("bc", "mt", "br", "fr", "visual", "motion", "shape", "language", "na-fusion", "collage")


def _records(rng: np.random.Generator, episodes: int, seeds: int, step: int) -> list:
    from collage.experiment.results import EvalRecord

    out = []
    for t in TASKS:
        for m in METHODS:
            p = rng.uniform(0.1, 0.9)
            for s in range(seeds):
                ok = tuple(bool(x) for x in rng.random(episodes) < p)
                starts = tuple(10**9 + e for e in range(episodes))
                out.append(EvalRecord(t, m, s, sum(ok) / episodes, episodes, ok, starts, step))
    return out


def synthetic(
    episodes: int, seeds: int = 3, curve_steps: int = 0, curve_episodes: int = 20
):  # -> RunResults
    from collage.experiment.results import RunResults, TaskWeights

    rng = np.random.default_rng(0)
    evals = _records(rng, episodes, seeds, 6000)
    curve = [
        r for i in range(curve_steps) for r in _records(rng, curve_episodes, seeds, 600 * (i + 1))
    ]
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
        curve=curve,
        weights=weights,
    )


def _changed(results, method: str):  # -> RunResults with one record of `method` flipped
    import dataclasses

    i = next(i for i, r in enumerate(results.evaluations) if r.method == method)
    r = results.evaluations[i]
    ok = tuple(not x for x in r.successes)
    evals = list(results.evaluations)
    evals[i] = dataclasses.replace(r, successes=ok, success_rate=sum(ok) / len(ok))
    return dataclasses.replace(results, evaluations=evals, statistics=None)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--curve-steps", type=int, default=0)
    ap.add_argument("--curve-episodes", type=int, default=20)
    args = ap.parse_args()

    from collage.experiment import stats
    from collage.experiment.results import RunResults
    from collage.experiment.stats import compute_statistics

    results = synthetic(
        args.episodes, curve_steps=args.curve_steps, curve_episodes=args.curve_episodes
    )
    compute_statistics(results)  # imports, first-call costs
    times: dict[str, list[float]] = {
        "compute_statistics fresh": [],
        "one visual record changed": [],
        "one bc record changed": [],
        "save": [],
        "load": [],
    }
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.repeat):
            stats._MEMO.clear()
            t0 = time.perf_counter()
            compute_statistics(results)
            times["compute_statistics fresh"].append(time.perf_counter() - t0)
            for method in ("visual", "bc"):
                changed = _changed(results, method)
                t0 = time.perf_counter()
                compute_statistics(changed)
                times[f"one {method} record changed"].append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            results.save(Path(tmp))
            times["save"].append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            RunResults.load(tmp)
            times["load"].append(time.perf_counter() - t0)
        size = (Path(tmp) / "results.json").stat().st_size
    print(
        f"{len(TASKS)} tasks x {len(METHODS)} methods x 3 seeds x {args.episodes} rollouts"
        f" + {args.curve_steps} curve steps x {args.curve_episodes}; "
        f"results.json {size / 1e3:.0f} kB"
    )
    for name, ts in times.items():
        print(
            f"{name:28s} median {1e3 * float(np.median(ts)):7.1f} ms  "
            f"(min {1e3 * min(ts):.1f}, max {1e3 * max(ts):.1f}, {args.repeat} runs)"
        )


if __name__ == "__main__":
    main()
