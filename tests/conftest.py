"""Every test's caches default to folders of its own, never the user's ~/.cache."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(autouse=True)
def _own_stage_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # collage run's default cache is the user's (collage.experiment.cache_place); a test
    # that sets no [run].cache writes here instead, as it wrote into its run folder before
    monkeypatch.setenv("COLLAGE_CACHE", str(tmp_path / "collage-cache"))
    # and the datasets' fingerprint memo (collage.data.fingerprint), likewise per test
    monkeypatch.setenv("COLLAGE_FINGERPRINT_CACHE", str(tmp_path / "fingerprints.sqlite3"))
