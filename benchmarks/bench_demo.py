"""`collage demo` wall time: the local executor against a sequential run and the floor.

Runs the demo config from an empty cache in each mode and measures, for each:
  wall     seconds from start to the printed table
  cpu      CPU seconds of every process the run started (workers of workers included:
           this script makes itself the child subreaper, so orphaned simulator workers
           are reaped here and their time is counted)
  floor    cpu / cores: the wall time of perfect packing on this machine
Modes: `local` (the default executor), `inline` (one stage at a time, new code), and
`sequential` (the runner before the stage graph, commit 91328e5, checked out into a
temporary git worktree; needs git and the repository's history).

    .venv/bin/python benchmarks/bench_demo.py [--modes local,inline,sequential] [--json OUT]

Each mode takes 10-15 minutes on a 2-core machine; run it on a quiet machine.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
SEQUENTIAL_COMMIT = "91328e5"  # the last runner without a stage graph


def _become_subreaper() -> None:
    libc = ctypes.CDLL("libc.so.6", use_errno=True)
    if libc.prctl(36, 1) != 0:  # PR_SET_CHILD_SUBREAPER
        raise OSError(ctypes.get_errno(), "prctl(PR_SET_CHILD_SUBREAPER) failed")


def _reap_all() -> None:
    while True:
        try:
            os.waitpid(-1, 0)
        except ChildProcessError:
            return


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def run_mode(mode: str, work: Path) -> dict[str, Any]:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    run_dir = work / f"demo-{mode}"
    cmd = [sys.executable, "-m", "collage.cli", "demo", "--run-dir", str(run_dir)]
    if mode == "inline":
        cmd += ["--executor", "inline"]
    if mode == "sequential":
        old = work / "sequential-src"
        subprocess.run(
            ["git", "-C", str(REPO), "worktree", "add", "--detach", str(old), SEQUENTIAL_COMMIT],
            check=True,
            capture_output=True,
        )
        env["PYTHONPATH"] = str(old / "src")
    log = work / f"{mode}.log"
    c0, t0 = _children_cpu(), time.perf_counter()
    with open(log, "w") as fh:
        proc = subprocess.run(cmd, env=env, stdout=fh, stderr=subprocess.STDOUT)
    wall = time.perf_counter() - t0
    _reap_all()  # orphaned workers of workers end with the run; count their CPU too
    cpu = _children_cpu() - c0
    if mode == "sequential":
        subprocess.run(
            ["git", "-C", str(REPO), "worktree", "remove", "--force", str(work / "sequential-src")],
            capture_output=True,
        )
    if proc.returncode != 0:
        raise SystemExit(f"{mode}: demo failed (exit {proc.returncode}); see {log}")
    table = log.read_text().split("Success rate (%)", 1)[-1].split("Report:", 1)[0]
    recorded = _recorded_cpu(run_dir)
    return {
        "mode": mode,
        "wall_s": wall,
        "cpu_s": cpu,
        "recorded_stage_cpu_s": recorded,
        "table": "Success rate (%)" + table.rstrip(),
    }


def _recorded_cpu(run_dir: Path) -> float | None:
    """What the run's own metadata counts (stages computed in this run)."""
    path = run_dir / "results.json"
    if not path.is_file():
        return None
    times = json.loads(path.read_text())["stage_times"]
    return sum(t["cpu_seconds"] for t in times if not t["cached"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--modes", default="local,inline,sequential")
    ap.add_argument("--json", help="also write the figures here")
    ap.add_argument("--keep", action="store_true", help="keep the run folders")
    args = ap.parse_args()
    _become_subreaper()
    cores = len(os.sched_getaffinity(0))
    work = Path(tempfile.mkdtemp(prefix="bench-demo-"))
    rows = []
    for mode in args.modes.split(","):
        row = run_mode(mode.strip(), work)
        row["floor_s"] = row["cpu_s"] / cores
        rows.append(row)
        print(
            f"{row['mode']:<10} wall {row['wall_s']:7.1f} s   cpu {row['cpu_s']:7.1f} s   "
            f"floor (cpu / {cores} cores) {row['floor_s']:7.1f} s   wall / floor "
            f"{row['wall_s'] / row['floor_s']:.2f}   run metadata counts "
            f"{row['recorded_stage_cpu_s'] or 0:.1f} CPU-s",
            flush=True,
        )
    print()
    for row in rows:
        print(f"[{row['mode']}]\n{row['table']}\n")
    out = {"cores": cores, "runs": rows}
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
