"""How much a reference policy's score moves with its training seed (issue 17).

COLLAGE weighs a modality's retrieved set by softmax(S / T) over its reference policy's
score S, and S comes from one training of that policy. Before reading a weight ordering as
a property of the sets, check it against the seed spread: this script trains the reference
stages of one target of a config again with other seeds (every input read from the run's
cache, so run `collage run CONFIG --until weigh` first) and prints each candidate's scores
and the weights each seed would give.

    .venv/bin/python benchmarks/reference_seeds.py configs/metaworld-control.toml \\
        --task door-unlock --seeds 1,2 [--candidates visual,motion] [--set KEY=VALUE]

Measured (2026-12-17, the control, door-unlock, `--seeds 1,2` after the run's seed 0; one
torch thread; 91 s for the 10 trainings): motion 4.27, 4.77, 4.19; visual 2.30, 3.00, 2.11;
shape 2.44, 2.80, 2.50; language -1.01, -0.49, 1.23; the target's own demos -1.51, -1.38,
-1.69. Every motion score is above every other candidate's, so COLLAGE's weights put
motion first on each seed (0.54 / 0.54 / 0.50 of the four modalities).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
from pathlib import Path

import numpy as np


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("config")
    ap.add_argument("--task", required=True, help="the target whose references to train again")
    ap.add_argument("--seeds", required=True, help="comma-separated reference seeds to add")
    ap.add_argument(
        "--candidates",
        default="",
        help="comma-separated (default: all of the "
        "target's reference stages: modalities, and 'target' for COLLAGE+T)",
    )
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a config override, as `collage run --set`",
    )
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    args = ap.parse_args(argv)

    import torch

    from collage.errors import UserError
    from collage.experiment.config import load_config
    from collage.experiment.runner import Runner
    from collage.weighting import softmax_weights

    try:
        seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    except ValueError:
        print(f"--seeds: integers separated by commas, got {args.seeds!r}", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)
    try:
        cfg = load_config(args.config, overrides=args.set)
        with tempfile.TemporaryDirectory() as run_dir:
            plan = Runner(cfg, run_dir).plan()
    except UserError as err:
        print(err, file=sys.stderr)
        return 2
    cache = Path(cfg.run.cache)
    refs = [n for n in plan.graph if n.kind == "reference" and n.label.task == args.task]
    wanted = [c for c in args.candidates.split(",") if c]
    if wanted:
        refs = [n for n in refs if n.label.detail in wanted]
    if not refs:
        have = sorted({n.label.task for n in plan.graph if n.kind == "reference"})
        print(
            f"--task {args.task}: no such reference stages (targets: {', '.join(have)})",
            file=sys.stderr,
        )
        return 2
    scores: dict[str, list[float]] = {}
    for node in refs:
        out = cache / node.kind / node.key / "reference.json"
        if not out.is_file():
            print(
                f"{node.label.detail}: its reference is not cached ({out}); run "
                f"`collage run {args.config} --until weigh` first",
                file=sys.stderr,
            )
            return 2
        got = [float(json.loads(out.read_text())["score"])]
        inputs = {name: cache / dep.kind / dep.key for name, dep in node.inputs}
        for seed in seeds:
            stage = dataclasses.replace(
                node.stage, reference=dataclasses.replace(node.stage.reference, seed=seed)
            )
            with tempfile.TemporaryDirectory() as tmp:
                stage.run(inputs, Path(tmp))
                got.append(float(json.loads((Path(tmp) / "reference.json").read_text())["score"]))
        scores[node.label.detail] = got
        print(f"{args.task} {node.label.detail}: scores {[round(s, 2) for s in got]}", flush=True)
    names = list(scores)
    mat = np.array([scores[n] for n in names])  # [candidates, seeds]
    mods = [i for i, n in enumerate(names) if not n.startswith("target")]
    temperature = cfg.weighting.temperature
    print(f"\nweights at T = {temperature} (seed #0 is the run's, then {args.seeds}):")
    short = [n.split(" ")[0] for n in names]
    for label, rows in (("COLLAGE", mods), ("COLLAGE+T", list(range(len(names))))):
        if label == "COLLAGE+T" and len(rows) == len(mods):
            continue  # no target candidate among the stages asked for
        print(f"{label:10s}  " + "  ".join(f"{short[i]:>8s}" for i in rows))
        for j in range(mat.shape[1]):
            w = softmax_weights(mat[rows, j].tolist(), temperature)
            print(f"  seed #{j:<3d}  " + "  ".join(f"{x:8.2f}" for x in w))
    spread = mat.max(axis=1) - mat.min(axis=1)
    print("score spread  " + "  ".join(f"{short[i]} {x:.2f}" for i, x in enumerate(spread)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
