"""Optical flow from frame i to frame i + j (clipped at the episode's end).

OpenCV DIS (default) or Farneback on grayscale frames resized to a square side; RAFT
through torchvision when torchvision and RAFT weights are present locally. Flow is
returned as `[2, size, size]` float32 in percent of the image side per `j` frames, so
its scale does not depend on the resolution it was computed at.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from pydantic import Field

from collage.data.episode import Episode
from collage.errors import UserError
from collage.features.base import select_cameras
from collage.features.visual import resize_frames
from collage.settings import IMAGE_SIZE_MAX, Positive, settings

METHODS = ("dis", "farneback", "raft")
DIS_PRESETS = {"ultrafast": 0, "fast": 1, "medium": 2}


@settings
@dataclass(frozen=True)
class FlowOptions:
    """How flow is computed. offset: j (the paper: 5). size: square side flow is computed
    and encoded at. method: dis | farneback | raft. raft_weights: a torchvision RAFT-large
    state dict file (method raft only)."""

    offset: Positive = 5
    size: Annotated[int, Field(ge=16, le=IMAGE_SIZE_MAX)] = 128
    method: str = "dis"
    dis_preset: str = "medium"
    raft_weights: str | None = None

    def check(self) -> None:
        if self.offset < 1:
            raise ValueError("offset must be >= 1")
        if self.size < 16 or self.size & (self.size - 1):
            raise ValueError("size must be a power of two >= 16")
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {', '.join(METHODS)}")
        if self.dis_preset not in DIS_PRESETS:
            raise ValueError(f"dis_preset must be one of {', '.join(DIS_PRESETS)}")
        if self.method == "raft":
            raft_model(self.raft_weights)  # fail before any work when RAFT is unusable


def raft_model(weights: str | None) -> Any:
    """torchvision RAFT-large with local weights, or a UserError saying what is missing."""
    try:
        from torchvision.models.optical_flow import raft_large
    except ImportError as err:
        raise UserError(
            "flow method raft: needs torchvision (a build matching the installed torch; not "
            "installed here) and a local RAFT-large weights file (raft_weights=PATH); "
            "use method=dis or method=farneback instead"
        ) from err
    if not weights or not Path(weights).is_file():
        raise UserError(
            f"raft_weights={weights}: flow method raft needs a local torchvision RAFT-large "
            "state dict file (Raft_Large_Weights, downloaded on a machine with internet)"
        )
    import torch

    model = raft_large(weights=None, progress=False)
    model.load_state_dict(torch.load(weights, map_location="cpu", weights_only=True))
    return model.eval()


def _gray(frames: np.ndarray, size: int) -> np.ndarray:
    import cv2

    small = resize_frames(frames, size)
    return np.stack([cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in small])


def _pairs(n_rows: int, start: int, t: int, offset: int, base: int) -> list[tuple[int, int]]:
    """(source, target) indices into a block loaded from `base` for frames `start` onward:
    frame i flows to min(i + j, t - 1). The last frame, which flows nowhere, repeats the
    flow of the frame before it (t - 2 to t - 1): a constant there (zero) would be the same
    vector in every episode, and per-state retrieval would match all episode ends exactly."""
    pairs = []
    for i in range(start, start + n_rows):
        src = i if i < t - 1 else max(0, t - 2)
        pairs.append((src - base, min(i + offset, t - 1) - base))
    return pairs


def flow_between(
    gray: np.ndarray, pairs: Sequence[tuple[int, int]], opts: FlowOptions
) -> np.ndarray:
    """Flow fields `[len(pairs), 2, size, size]` float32 between grayscale frames."""
    import cv2

    out = np.empty((len(pairs), 2, opts.size, opts.size), dtype=np.float32)
    dis = cv2.DISOpticalFlow_create(DIS_PRESETS[opts.dis_preset]) if opts.method == "dis" else None
    for k, (a, b) in enumerate(pairs):
        if a == b:
            out[k] = 0.0  # a one-frame episode: no motion to see
            continue
        if dis is not None:
            f = dis.calc(gray[a], gray[b], None)
        else:
            f = cv2.calcOpticalFlowFarneback(gray[a], gray[b], None, 0.5, 3, 15, 3, 5, 1.2, 0)
        out[k] = f.transpose(2, 0, 1)
    out *= 100.0 / opts.size
    return out


def _raft_flow(frames: np.ndarray, pairs: Sequence[tuple[int, int]], opts: FlowOptions) -> Any:
    import torch

    model = raft_model(opts.raft_weights)
    size = max(128, opts.size)  # RAFT needs sides divisible by 8 and >= 128
    img = torch.from_numpy(resize_frames(frames, size)).permute(0, 3, 1, 2).float() / 127.5 - 1
    src = img[[a for a, _ in pairs]]
    dst = img[[b for _, b in pairs]]
    with torch.inference_mode():
        flow = model(src, dst)[-1]
    flow = torch.nn.functional.interpolate(flow, size=(opts.size, opts.size), mode="area")
    return (flow * (100.0 / size)).numpy().astype(np.float32)


def flow_inputs(
    episode: Episode, cameras: Sequence[str] | None, start: int, stop: int, opts: FlowOptions
) -> np.ndarray:
    """Flow `[stop - start, cameras, 2, size, size]` from frame i to min(i + j, T - 1)
    (the last frame: from T - 2, see `_pairs`)."""
    names = select_cameras(episode, cameras, ("rgb",))
    t = len(episode)
    base = max(0, min(start, t - 2))  # the last frame needs the one before it
    end = min(t, stop + opts.offset)
    out = np.empty((stop - start, len(names), 2, opts.size, opts.size), dtype=np.float32)
    for c, name in enumerate(names):
        rgb = episode.cameras[name].rgb
        assert rgb is not None
        frames = np.asarray(rgb[base:end])
        pairs = _pairs(stop - start, start, t, opts.offset, base)
        if opts.method == "raft":
            out[:, c] = _raft_flow(frames, pairs, opts)
        else:
            out[:, c] = flow_between(_gray(frames, opts.size), pairs, opts)
    return out
