"""Decode only the requested frames of a video file with PyAV (seek, then decode forward)."""

from __future__ import annotations

from collections.abc import Sequence
from fractions import Fraction
from pathlib import Path

import numpy as np

from collage.errors import UserError

# Re-seek instead of decoding forward when the next wanted frame is this far ahead.
SEEK_GAP_S = 2.0


def decode_frames(path: str | Path, timestamps: Sequence[float], fps: float) -> np.ndarray:
    """RGB frames [N, H, W, 3] uint8 at `timestamps` (seconds, any order, repeats allowed).

    A frame matches a timestamp within half a frame period. Reading stops as soon as
    every requested frame is decoded, so a short window of a long video stays cheap.
    """
    import av

    path = Path(path)
    if len(timestamps) == 0:
        raise ValueError("no timestamps requested")
    wanted = np.asarray(timestamps, dtype=np.float64)
    order = np.unique(wanted)
    tol = 0.5 / fps
    found: dict[float, np.ndarray] = {}
    try:
        container = av.open(str(path))
    except (av.error.FFmpegError, OSError) as err:
        from collage.data import lfs

        why = lfs.HINT if lfs.is_pointer(path) else f"cannot open video: {err}"
        raise UserError(f"{path}: {why}") from None
    with container:
        if not container.streams.video:
            raise UserError(f"{path}: no video stream")
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        time_base = stream.time_base or Fraction(1, 1_000_000)
        start = float(stream.start_time * time_base) if stream.start_time is not None else 0.0
        i = 0
        try:
            while i < len(order):
                target = order[i]
                container.seek(
                    int((target + start - tol) / time_base),
                    stream=stream,
                    backward=True,
                    any_frame=False,
                )
                for frame in container.decode(stream):
                    if frame.pts is None:
                        continue
                    t = float(frame.pts * time_base) - start
                    if t < order[i] - tol:
                        continue
                    while i < len(order) and abs(t - order[i]) <= tol:
                        found[order[i]] = frame.to_ndarray(format="rgb24")
                        i += 1
                    if i >= len(order):
                        break
                    if t > order[i] + tol:
                        raise UserError(
                            f"{path}: no frame at t={order[i]:.4f}s (timestamps do not match "
                            "the video)"
                        )
                    if order[i] - t > SEEK_GAP_S:
                        break  # far ahead: seek again rather than decode everything between
                else:
                    if i < len(order):
                        raise UserError(
                            f"{path}: video ends before t={order[i]:.4f}s (truncated video?)"
                        )
        except av.error.FFmpegError as err:
            raise UserError(f"{path}: cannot decode video (corrupt?): {err}") from None
    return np.stack([found[t] for t in wanted])
