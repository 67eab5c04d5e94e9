"""Golden stage keys: the `--dry-run` keys of the shipped configs (and the demo's).

A refactor must leave them equal (a changed key recomputes that stage and everything
after it in every user's cache). A change that means to alter keys regenerates the file
and says which stage kinds changed and why:

    PYTHONPATH=src python tests/test_stage_keys.py    # rewrites tests/golden/stage_keys.json
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "tests" / "golden" / "stage_keys.json"
CONFIGS = ("demo", "metaworld-ml45-cpu", "metaworld-ml45")  # libero10 needs LIBERO's files


def stage_keys(tmp: Path) -> dict[str, list[str]]:
    """Every config's stages as sorted "kind key" lines (no data is made or read)."""
    from collage.config import load_config, parse_config
    from collage.experiment.demo import DEMO_CONFIG
    from collage.experiment.runner import Runner

    cfgs = {"demo": parse_config(DEMO_CONFIG, "<demo config>")}
    for name in CONFIGS:
        cfgs[f"configs/{name}.toml"] = load_config(str(ROOT / "configs" / f"{name}.toml"))
    out = {}
    for name, cfg in cfgs.items():
        runner = Runner(cfg, tmp / "run")
        runner.validate()
        out[name] = sorted(f"{n.kind} {n.key}" for n in runner.plan().graph)
    return out


def test_shipped_configs_keep_their_stage_keys(tmp_path: Path) -> None:
    golden = json.loads(GOLDEN.read_text())
    now = stage_keys(tmp_path)
    assert set(now) == set(golden)
    for name in golden:
        gone = sorted(set(golden[name]) - set(now[name]))
        new = sorted(set(now[name]) - set(golden[name]))
        assert not gone and not new, f"{name}: keys changed; gone {gone[:5]}, new {new[:5]}"
    assert not (tmp_path / "run").exists()  # planning made nothing


if __name__ == "__main__":
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        GOLDEN.write_text(json.dumps(stage_keys(Path(tmp)), indent=1, sort_keys=True) + "\n")
    sys.exit(0)
