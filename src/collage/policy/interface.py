"""What a trained policy expects from a robot and gives back: its `interface`.

Recorded in the checkpoint at training time (`describe`) from the data it trained on, and
checked on every observation at inference (`check_observation`), so a robot that sends a
wrong key, shape, dtype or camera resolution gets one line naming the key, what was
expected and what came, instead of a numpy broadcast error deep inside the model.

  observation     {key: {"shape": [...], "dtype": "float32"}} in the order the model
                  concatenates them (the low-dim `obs_keys`)
  cameras         {camera: {"shape": [H, W, 3], "dtype": "uint8", "orientation": ...}}:
                  observation key "image/<camera>", frames as the training data had them
                  (and "dataset_camera": the target's own name for it, where a config
                  entry's camera_map renamed it)
  action          {"dim": A, "key": the dataset key the actions came from, "names": ...}
  fps             the training data's control rate, when the data records one
  action_chunk, frame_stack, instructions, collage_version, training_data (fingerprints)
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from collage.data.episode import Dataset
from collage.errors import UserError

IMAGE_PREFIX = "image/"


class ObservationError(UserError, ValueError):
    """An observation that does not match the policy's interface (one line)."""


def describe(
    obs_keys: Sequence[str],
    cameras: Sequence[str],
    target: Dataset,
    *,
    action_chunk: int,
    frame_stack: int,
    instructions: Sequence[str],
    training_data: Mapping[str, str],
) -> dict[str, Any]:
    """The interface of a policy trained with these inputs, read off `target`'s first
    episode (every training dataset has the same widths: the frame store checked that)."""

    ep = target[0]
    observation = {}
    for key in obs_keys:
        arr = ep.ee_pos if key == "ee_pos" else ep.low_dim[key]
        observation[key] = {"shape": [int(s) for s in np.shape(arr)[1:]], "dtype": "float32"}
    meta = target.meta
    renamed = meta.get("camera_map") or {}  # a config entry's camera_map: run -> dataset
    cams = {}
    for cam in cameras:
        res = ep.cameras[cam].resolution if cam in ep.cameras else None
        cams[cam] = {
            "key": IMAGE_PREFIX + cam,
            "shape": [res[0], res[1], 3] if res else None,
            "dtype": "uint8",
            "orientation": str(meta.get("image_orientation", "as-stored")),
            **({"dataset_camera": renamed[cam]} if cam in renamed else {}),
        }
    fps = meta.get("fps")
    return {
        "observation": observation,
        "observation_width": int(sum(int(np.prod(v["shape"])) for v in observation.values())),
        "observation_keys": list(obs_keys),
        "cameras": cams,
        "action": {
            "dim": int(ep.actions.shape[1]),
            "key": meta.get("action_key"),
            "names": meta.get("action_names"),
        },
        "fps": float(fps) if fps else None,
        "fps_source": meta.get("fps_source") if fps else None,
        "action_chunk": int(action_chunk),
        "frame_stack": int(frame_stack),
        "instructions": sorted(instructions),
        "collage_version": collage_version(),
        "training_data": dict(training_data),
    }


def collage_version() -> str:
    """The installed collage's version (read from its metadata: this layer is below the
    package's __init__)."""
    import importlib.metadata

    try:
        return importlib.metadata.version("collage")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def minimal_interface(spec: Any) -> dict[str, Any]:
    """What a spec alone says (a policy built in memory, without a checkpoint): the keys,
    their total width, and the cameras without their resolution."""
    return {
        "observation_keys": list(spec.model.obs_keys),
        "observation": {},
        "cameras": {c: {"shape": None, "dtype": "uint8"} for c in spec.cameras},
    }


def blank_observation(
    interface: Mapping[str, Any], *, lowdim_width: int, frame_side: int = 64
) -> dict[str, np.ndarray]:
    """An all-zero observation the interface accepts (a server's warm-up call). Without
    recorded per-key shapes (an old checkpoint) the first key carries the whole width; a
    camera without a recorded resolution gets `frame_side`² frames."""
    keys = list(interface.get("observation_keys") or [])
    shapes = interface.get("observation") or {}
    obs: dict[str, np.ndarray] = {}
    for i, key in enumerate(keys):
        shape = (shapes.get(key) or {}).get("shape")
        obs[key] = np.zeros(
            shape if shape is not None else (lowdim_width if i == 0 else 0,), np.float32
        )
    for cam, spec in (interface.get("cameras") or {}).items():
        obs[IMAGE_PREFIX + cam] = np.zeros(
            spec.get("shape") or (frame_side, frame_side, 3), np.uint8
        )
    return obs


def check_observation(
    interface: Mapping[str, Any], obs: Any, *, lowdim_width: int, where: str = "observation"
) -> None:
    """Raise `ObservationError` naming the first key that does not match (every missing key
    at once). Low-dim values may be arrays, numbers or lists of numbers."""
    if not isinstance(obs, Mapping):
        raise ObservationError(
            f"{where}: expected a mapping of key -> array, got {type(obs).__name__}"
        )
    keys = list(interface.get("observation_keys") or [])
    shapes = interface.get("observation") or {}
    cameras = interface.get("cameras") or {}
    wanted = [*keys, *(IMAGE_PREFIX + c for c in cameras)]
    if missing := [k for k in wanted if k not in obs]:
        has = ", ".join(sorted(str(k) for k in obs)) or "nothing"
        raise ObservationError(
            f"{where}: missing {', '.join(map(repr, missing))} (the policy "
            f"reads {', '.join(wanted)}; got {has})"
        )
    total = 0
    for key in keys:
        want = shapes.get(key)
        try:
            arr = np.asarray(obs[key])
        except ValueError as err:  # a ragged list
            raise ObservationError(f"{where}[{key!r}]: not a numeric array ({err})") from None
        if arr.dtype.kind not in "fiub":
            raise ObservationError(
                f"{where}[{key!r}]: expected numbers ({_expected(want)}), got dtype {arr.dtype}"
            )
        if (
            want is not None
            and want.get("shape") is not None
            and list(arr.shape) != list(want["shape"])
            and not (arr.ndim <= 1 and arr.size == int(np.prod(want["shape"])))
        ):
            raise ObservationError(
                f"{where}[{key!r}]: expected shape {tuple(want['shape'])}, got {arr.shape}"
            )
        if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
            raise ObservationError(f"{where}[{key!r}]: holds NaN or infinity")
        total += arr.size
    if total != lowdim_width:
        raise ObservationError(
            f"{where}: the low-dim keys {keys} hold {total} numbers, the "
            f"policy reads {lowdim_width}"
        )
    for cam, spec in cameras.items():
        key = IMAGE_PREFIX + cam
        arr = obs[key]
        if not isinstance(arr, np.ndarray) or arr.dtype != np.uint8:
            got = arr.dtype if isinstance(arr, np.ndarray) else type(arr).__name__
            raise ObservationError(
                f"{where}[{key!r}]: expected a uint8 image {_shape(spec)}, got {got}"
            )
        want = spec.get("shape")
        if (
            arr.ndim != 3
            or arr.shape[2] != 3
            or min(arr.shape) == 0
            or (want is not None and list(arr.shape) != list(want))
        ):
            raise ObservationError(
                f"{where}[{key!r}]: expected an RGB frame of shape {_shape(spec)}, got {arr.shape}"
            )


def _shape(spec: Mapping[str, Any] | None) -> str:
    shape = (spec or {}).get("shape")
    return str(tuple(shape)) if shape is not None else "(H, W, 3)"


def _expected(spec: Mapping[str, Any] | None) -> str:
    if not spec:
        return "an array"
    return f"{spec.get('dtype', 'float32')} of shape {tuple(spec['shape'])}"
