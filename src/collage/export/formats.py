"""The export formats and LeRobot's camera storage modes: the names the CLI offers and the
writers accept (one list each)."""

from __future__ import annotations

FORMATS: tuple[str, ...] = ("robomimic", "lerobot")
# LeRobot cameras: lossless H.264 RGB, lossy H.264 (yuv420p, crf 18), PNG in the parquet
VIDEO_MODES: tuple[str, ...] = ("lossless", "h264", "png")
