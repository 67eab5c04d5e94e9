"""Run `collage demo` and rewrite the README's demo block with what it printed.

The block between `<!-- demo-output:start -->` and `<!-- demo-output:end -->` in README.md
becomes: the date, the machine (CPU model, cores, memory), the wall time, and the demo's
summary as printed (the table, the curve, each method against BC, the evidence line), so
the README shows what a newcomer's first run prints instead of a table typed in by hand.

    .venv/bin/python benchmarks/readme_demo.py [--run-dir DIR] [--install-seconds S]
    .venv/bin/python benchmarks/readme_demo.py --from-log OUT.txt --wall-seconds S

`--from-log` takes a demo's saved stdout instead of running one (a run measured elsewhere,
e.g. on a fresh clone); `--install-seconds` adds the setup's wall time to the block. Run it
on a quiet machine: the wall time is part of what it writes.
"""

from __future__ import annotations

import argparse
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
START, END = "<!-- demo-output:start -->", "<!-- demo-output:end -->"
# What the block keeps of the output: from the table's title to the end of the summary.
FIRST = "Success rate (%)"
LAST_BEFORE = ("Policies (", "Report:", "Total time:")


def machine() -> str:
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem = ""
    try:
        kb = int(re.search(r"MemTotal:\s+(\d+)", Path("/proc/meminfo").read_text())[1])
        mem = f", {kb / 2**20:.0f} GiB"
    except (OSError, TypeError):
        pass
    return f"{model}, {os.cpu_count()} cores{mem}"


def summary_of(stdout: str) -> str:
    lines = stdout.splitlines()
    start = next((i for i, line in enumerate(lines) if line.startswith(FIRST)), None)
    if start is None:
        raise SystemExit("readme_demo: the output holds no success table (did the demo fail?)")
    end = next(
        (i for i in range(start, len(lines)) if lines[i].startswith(LAST_BEFORE)), len(lines)
    )
    return "\n".join(line.rstrip() for line in lines[start:end]).strip()


def block(summary: str, wall: float, install: float | None) -> str:
    when = time.strftime("%Y-%m-%d")
    took = f"{wall / 60:.0f} min {wall % 60:02.0f} s"
    if install is not None:
        took += (
            f" for the run, {install / 60:.0f} min {install % 60:02.0f} s for the "
            "install before it (a fresh clone)"
        )
    return (
        f"{START}\nPrinted by `collage demo` on {when} ({machine()}; wall time {took}; "
        f"written by `benchmarks/readme_demo.py`):\n\n```\n{summary}\n```\n{END}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run-dir", type=Path, default=None, help="default: a temporary folder")
    ap.add_argument("--from-log", type=Path, default=None, help="a demo's saved stdout")
    ap.add_argument("--wall-seconds", type=float, default=None, help="with --from-log")
    ap.add_argument("--install-seconds", type=float, default=None)
    args = ap.parse_args()
    if args.from_log is not None:
        if args.wall_seconds is None:
            raise SystemExit("readme_demo: --from-log needs --wall-seconds")
        stdout, wall = args.from_log.read_text(), args.wall_seconds
    else:
        run_dir = args.run_dir or Path(tempfile.mkdtemp(prefix="collage-demo-")) / "demo"
        t0 = time.perf_counter()
        done = subprocess.run(
            [sys.executable, "-m", "collage.cli", "demo", "--run-dir", str(run_dir), "--quiet"],
            capture_output=True,
            text=True,
            check=False,
        )
        wall = time.perf_counter() - t0
        if done.returncode != 0:
            raise SystemExit(
                f"readme_demo: the demo failed ({done.returncode}):\n{done.stderr[-2000:]}"
            )
        stdout = done.stdout
    text = README.read_text()
    if text.count(START) != 1 or text.count(END) != 1:
        raise SystemExit(f"readme_demo: README.md needs one {START} ... {END} block")
    new = re.sub(
        re.escape(START) + r".*?" + re.escape(END),
        lambda _: block(summary_of(stdout), wall, args.install_seconds),
        text,
        flags=re.S,
    )
    tmp = README.with_name(".README.md.partial")
    tmp.write_text(new)
    tmp.replace(README)
    print(f"README.md: demo block rewritten ({wall:.0f} s run)")


if __name__ == "__main__":
    main()
