"""Where `collage run` keeps its stages when `[run].cache` is unset: the user's cache, a
run folder's own cache/ where it has one, [run].cache over both."""

from __future__ import annotations

from pathlib import Path

import pytest

from collage.experiment.cache_place import cache_root, user_cache
from collage.experiment.config import parse_config

CONFIG = """
[data]
source = "metaworld"
prior_tasks = ["door-open"]
target_tasks = ["door-lock"]
"""


def _root(tmp_path: Path, run_dir: Path, cache: str = "") -> Path:
    text = CONFIG + (f'[run]\ncache = "{cache}"\n' if cache else "")
    cfg = parse_config(text, str(tmp_path / "exp.toml"), check_paths=False)
    return cache_root(cfg, run_dir)


def test_the_user_cache_comes_from_collage_cache_else_xdg_else_home(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("COLLAGE_CACHE", str(tmp_path / "mine"))
    assert user_cache() == tmp_path / "mine"
    monkeypatch.delenv("COLLAGE_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert user_cache() == tmp_path / "xdg" / "collage" / "stages"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert user_cache() == tmp_path / "home" / ".cache" / "collage" / "stages"


def test_a_run_folder_shares_the_user_cache_unless_it_has_its_own(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("COLLAGE_CACHE", str(tmp_path / "user"))
    a, b = tmp_path / "runs" / "a", tmp_path / "runs" / "b"
    assert _root(tmp_path, a) == _root(tmp_path, b) == (tmp_path / "user").resolve()
    (b / "cache").mkdir(parents=True)  # a run folder made before the user cache
    assert _root(tmp_path, b) == (b / "cache").resolve()
    # [run].cache wins over both, relative to the config file
    assert _root(tmp_path, b, "shared") == (tmp_path / "shared").resolve()
    assert _root(tmp_path, a, "shared") == (tmp_path / "shared").resolve()
