"""Benchmark: `collage info` on a synthetic LIBERO-90-sized folder (90 files x 50 demos).

Builds the folder in a temporary directory (LIBERO layout: `data.attrs["problem_info"]`,
`obs/agentview_rgb`, `obs/eye_in_hand_rgb`, `obs/ee_pos`, joint/gripper states, a
robosuite `model_file` attribute per demo), then times `collage info --json` in a
subprocess and reports its peak RSS. Goals: a few seconds, under 500 MB.

    .venv/bin/python benchmarks/bench_info.py [--files 90] [--demos 50] [--steps 40]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np
from tqdm import tqdm

RSS_LIMIT_MB = 500


def make_libero_folder(root: Path, files: int, demos: int, steps: int, size: int) -> int:
    rng = np.random.default_rng(0)
    frames = 0
    for k in tqdm(range(files), desc="synthesising", unit="file"):
        instruction = f"task number {k} put the object somewhere"
        path = root / f"SCENE{k % 10}_task_{k:02d}_demo.hdf5"
        with h5py.File(path, "w") as f:
            data = f.create_group("data")
            data.attrs["problem_info"] = json.dumps(
                {
                    "problem_name": "libero_tabletop_manipulation",
                    "domain_name": "robosuite",
                    "language_instruction": instruction,
                }
            )
            data.attrs["env_args"] = json.dumps({"env_name": "x", "type": 1, "env_kwargs": {}})
            for d in range(demos):
                t = steps + int(rng.integers(-steps // 4, steps // 4 + 1))
                g = data.create_group(f"demo_{d}")
                g.attrs["num_samples"] = t
                g.attrs["model_file"] = "<mujoco>" + "x" * 2000 + "</mujoco>"
                g.create_dataset("actions", data=rng.standard_normal((t, 7)))
                obs = g.create_group("obs")
                img = np.zeros((t, size, size, 3), np.uint8)
                img[:, :4, :4] = 200
                for cam in ("agentview_rgb", "eye_in_hand_rgb"):
                    obs.create_dataset(cam, data=img, chunks=(1, size, size, 3), compression="lzf")
                obs.create_dataset("ee_pos", data=rng.standard_normal((t, 3)))
                obs.create_dataset("ee_ori", data=rng.standard_normal((t, 3)))
                obs.create_dataset("joint_states", data=rng.standard_normal((t, 7)))
                obs.create_dataset("gripper_states", data=rng.standard_normal((t, 2)))
                frames += t
    return frames


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--files", type=int, default=90)
    ap.add_argument("--demos", type=int, default=50)
    ap.add_argument("--steps", type=int, default=40, help="mean demo length")
    ap.add_argument("--size", type=int, default=32, help="image height = width")
    args = ap.parse_args()
    collage = Path(sys.executable).with_name("collage")
    cmd = [str(collage)] if collage.exists() else [sys.executable, "-m", "collage.cli"]
    with tempfile.TemporaryDirectory(prefix="bench_info_") as tmp:
        root = Path(tmp) / "libero_90"
        root.mkdir()
        t0 = time.perf_counter()
        frames = make_libero_folder(root, args.files, args.demos, args.steps, args.size)
        size_mb = sum(p.stat().st_size for p in root.iterdir()) / 2**20
        print(
            f"synthesised {args.files * args.demos} episodes, {frames} frames, "
            f"{size_mb:.0f} MB in {time.perf_counter() - t0:.1f}s"
        )
        t0 = time.perf_counter()
        proc = subprocess.run(
            [*cmd, "info", str(root), "--json"], capture_output=True, text=True, check=False
        )
        wall = time.perf_counter() - t0
        usage = resource.getrusage(resource.RUSAGE_CHILDREN)
        peak_mb = usage.ru_maxrss / 1024
        cpu = usage.ru_utime + usage.ru_stime  # less sensitive to a busy machine than wall
    if proc.returncode != 0:
        print(proc.stderr, file=sys.stderr)
        return 1
    out = json.loads(proc.stdout)
    ok = (
        out["episodes"] == args.files * args.demos
        and out["frames"] == frames
        and len(out["tasks"]) == args.files
    )
    print(
        f"collage info: {wall:.2f}s wall, {cpu:.2f}s CPU, peak RSS {peak_mb:.0f} MB "
        f"(limit {RSS_LIMIT_MB} MB); episodes={out['episodes']} frames={out['frames']} "
        f"tasks={len(out['tasks'])} correct={ok}"
    )
    return 0 if ok and peak_mb < RSS_LIMIT_MB else 1


if __name__ == "__main__":
    sys.exit(main())
