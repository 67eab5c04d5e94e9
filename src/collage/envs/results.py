"""What every simulator's `evaluate` returns, and the pieces their rollout loops share.

`EvalResult` / `EpisodeRecord` are one format for all simulators (Meta-World, LIBERO), so
the evaluate stage writes one `eval.json` shape whichever ran. `seed_globals` makes a
stochastic policy reproducible whichever worker runs an episode; `write_video` writes a
rollout atomically.
"""

from __future__ import annotations

import os
import random
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from collage.errors import UserError

VIDEO_SUFFIXES = (".mp4", ".gif")
VIDEO_FPS = 30


@dataclass(frozen=True)
class EpisodeRecord:
    episode: int
    seed: int
    success: bool
    steps: int


@dataclass
class EvalResult:
    task: str
    instruction: str
    success_rate: float
    episodes: list[EpisodeRecord]
    video_path: Path | None = None

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["video_path"] = str(self.video_path) if self.video_path else None
        return d


def seed_globals(seed: int) -> None:
    """Seed Python's, NumPy's and (when loaded) torch's global generators."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.manual_seed(seed)


def check_video_path(video_path: str | os.PathLike[str] | None) -> Path | None:
    """The video's path, refused before any rollout when its suffix is wrong or it exists."""
    if video_path is None:
        return None
    path = Path(video_path).expanduser()
    if path.suffix.lower() not in VIDEO_SUFFIXES:
        raise UserError(f"{path}: video must end in {' or '.join(VIDEO_SUFFIXES)}")
    if path.exists():
        raise UserError(f"{path}: already exists (refusing to overwrite)")
    return path


def write_video(path: Path, frames: Sequence[np.ndarray], fps: int = VIDEO_FPS) -> Path:
    """MP4 (H.264 via PyAV) or GIF (Pillow) by suffix; written to a temp name, renamed."""
    import imageio.v3 as iio

    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(
        prefix=f".{path.stem}.", suffix=f".partial{path.suffix}", dir=path.parent
    )
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        stack = np.stack(frames)
        if path.suffix.lower() == ".gif":
            iio.imwrite(tmp, stack, plugin="pillow", duration=1000 / fps, loop=0)
        else:
            iio.imwrite(tmp, stack, plugin="pyav", fps=fps, codec="libx264")
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path
