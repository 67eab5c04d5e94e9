"""Where `collage run` keeps its stage store when `[run].cache` is unset: one cache per
user, outside every run folder, so a new run folder with one setting changed reuses every
unchanged stage (docs/configuration.md, "Where the cache lives").

In order: `[run].cache` (relative to the config file); the run folder's own `cache/`
when it has one (a run made before this default: resuming it keeps its stages);
`$COLLAGE_CACHE`; `$XDG_CACHE_HOME/collage/stages`, else `~/.cache/collage/stages`.
"""

from __future__ import annotations

import os
from pathlib import Path

from collage.experiment.config import ExperimentConfig, resolve_path

ENV = "COLLAGE_CACHE"
LEGACY = "cache"  # the run folder's own cache, the default before the user cache


def user_cache() -> Path:
    """The per-user stage cache: $COLLAGE_CACHE, else the platform's user cache folder."""
    if own := os.environ.get(ENV, "").strip():
        return Path(own).expanduser()
    base = os.environ.get("XDG_CACHE_HOME", "").strip() or os.path.join("~", ".cache")
    return Path(base).expanduser() / "collage" / "stages"


def cache_root(config: ExperimentConfig, run_dir: Path) -> Path:
    """The stage store's folder for a run of `config` into `run_dir` (absolute)."""
    if config.run.cache:
        return resolve_path(config, config.run.cache).resolve()
    legacy = run_dir / LEGACY
    if legacy.is_dir():
        return legacy.resolve()
    return user_cache().resolve()
