"""The `collage run --dry-run` keys of the shipped Meta-World configs, as a golden file.

A stage key is the content address of a stage's output: a change that moves one makes
every run recompute it and everything downstream. `tests/test_golden_keys.py` compares
the keys planned now with `dry_run_keys.json`; a change meant to move keys updates the
file with

    python tests/golden/dry_run_keys.py --write

and says in its commit which stage kinds moved and why. Configs with user files
(libero10.toml) name placeholder paths, so only the generated-data configs are covered,
and the config `collage demo` runs.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
GOLDEN = Path(__file__).with_suffix(".json")
CONFIGS = (
    "demo.toml",
    "metaworld-ml45-cpu.toml",
    "metaworld-ml45.toml",
    "metaworld-ml45-curves.toml",
    "metaworld-control.toml",
    "metaworld-offline-check.toml",
)
DEMO = "collage demo"  # the config the demo command embeds


def planned_keys() -> dict[str, dict[str, str]]:
    """{config: {"<kind> <label>": key}} for every stage of each config's plan."""
    from collage.experiment.config import load_config, parse_config
    from collage.experiment.demo import DEMO_CONFIG
    from collage.experiment.runner import Runner

    configs = {DEMO: parse_config(DEMO_CONFIG, "<demo config>")}
    configs |= {name: load_config(ROOT / "configs" / name) for name in CONFIGS}
    out: dict[str, dict[str, str]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, cfg in configs.items():
            runner = Runner(cfg, Path(tmp) / name)
            runner.validate()  # what `collage run` checks first (no data is made)
            plan = runner.plan()
            rows: dict[str, str] = {}
            for node in plan.graph:
                label = f"{node.kind} {node.label.text()}".strip()
                while label in rows:  # same label twice (e.g. shared stages): number them
                    label += "'"
                rows[label] = node.key
            out[name] = rows
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--write", action="store_true", help="rewrite the golden file")
    args = parser.parse_args()
    keys = planned_keys()
    if args.write:
        GOLDEN.write_text(json.dumps(keys, indent=1, sort_keys=True) + "\n")
        print(f"wrote {GOLDEN} ({sum(map(len, keys.values()))} stages)")
        return 0
    old = json.loads(GOLDEN.read_text())
    moved = {
        c: sorted(
            {
                k.split(" ")[0]
                for k in set(old.get(c, {})) | set(keys[c])
                if old.get(c, {}).get(k) != keys[c].get(k)
            }
        )
        for c in keys
    }
    print(json.dumps(moved, indent=1))
    return 0 if not any(moved.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
