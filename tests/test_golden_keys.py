"""The shipped configs' stage keys are pinned: a change that moves them is deliberate.

Moving a key recomputes that stage and everything after it in every cache (hours for the
CPU tier). When a change means to, rewrite the golden file (`python
tests/golden/dry_run_keys.py --write`) and say in the commit which kinds moved and why.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent / "golden"))

from dry_run_keys import GOLDEN, planned_keys


def test_dry_run_keys_of_the_shipped_configs_are_unchanged() -> None:
    golden = json.loads(GOLDEN.read_text())
    keys = planned_keys()
    assert sorted(keys) == sorted(golden)
    for config, rows in keys.items():
        old = golden[config]
        assert sorted(rows) == sorted(old), f"{config}: stages added or removed"
        moved = sorted(label for label in rows if rows[label] != old[label])
        assert not moved, f"{config}: keys moved for {moved[:5]} (+{max(0, len(moved) - 5)})"
