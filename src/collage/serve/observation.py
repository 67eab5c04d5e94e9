"""An observation received over the wire, checked against what the policy reads.

The policy itself fails deep inside numpy on a wrong observation (or with a bare KeyError);
the server checks each request first, so the client hears which key is wrong, what was
expected and what came. What can be checked: every low-dimensional key present as a numeric
scalar or vector of finite values, the widths adding up to the policy's `lowdim_dim` (a
key's own width only where it is known: a single key has them all), every camera the policy
reads present as uint8 [H, W, 3], and a camera's frame size unchanged within an episode
(the frames of a window are stacked).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

# Request keys that are not observation entries: the episode-start flag and the instruction.
RESET_KEY = "reset"
PROMPT_KEYS = ("prompt", "instruction")
RESERVED_KEYS = (RESET_KEY, *PROMPT_KEYS)


class BadObservation(ValueError):
    """An observation the policy cannot read; the message names the key and the problem."""


def _describe(value: Any) -> str:
    if isinstance(value, np.ndarray | np.generic):
        return f"{value.dtype} {list(np.shape(value))}"
    return type(value).__name__


@dataclass(frozen=True)
class ObservationSpec:
    """What an observation must hold for one policy."""

    lowdim_keys: tuple[str, ...]
    lowdim_dim: int
    cameras: tuple[str, ...]
    widths: Mapping[str, int] = field(default_factory=dict)  # per-key widths, where known

    @classmethod
    def of(cls, policy: Any) -> ObservationSpec:
        """The spec of a `CheckpointPolicy` (anything with `.spec` and `.cameras`)."""
        keys = tuple(policy.spec.model.obs_keys)
        total = int(policy.spec.lowdim_dim)
        # Checkpoints record only the total width; with one key that is the key's width.
        widths = {keys[0]: total} if len(keys) == 1 else {}
        return cls(keys, total, tuple(policy.cameras), widths)

    @property
    def keys(self) -> tuple[str, ...]:
        return (*self.lowdim_keys, *(f"image/{c}" for c in self.cameras))

    def check(
        self, obs: Any, previous: Mapping[str, np.ndarray] | None = None
    ) -> dict[str, np.ndarray]:
        """The entries of `obs` the policy reads, as arrays; `previous` is the episode's last
        observation (its frame sizes must match). Raises `BadObservation`."""
        if not isinstance(obs, Mapping):
            raise BadObservation(f"an observation must be a map of names to arrays, got "
                                 f"{type(obs).__name__}")
        missing = [k for k in self.keys if k not in obs]
        if missing:
            has = sorted(str(k) for k in obs if k not in RESERVED_KEYS)
            raise BadObservation(
                f"missing {', '.join(repr(k) for k in missing)} (the policy reads "
                f"{', '.join(self.keys)}; the observation has {', '.join(has) or 'nothing'})"
            )
        out: dict[str, np.ndarray] = {}
        sizes: dict[str, int] = {}
        for key in self.lowdim_keys:
            out[key], sizes[key] = self._lowdim(key, obs[key])
        total = sum(sizes.values())
        if total != self.lowdim_dim:
            parts = " + ".join(f"{k}={n}" for k, n in sizes.items())
            raise BadObservation(
                f"the low-dim entries hold {total} values ({parts}), the policy expects "
                f"{self.lowdim_dim} in total"
            )
        for cam in self.cameras:
            key = f"image/{cam}"
            out[key] = self._image(key, obs[key], previous)
        return out

    def _lowdim(self, key: str, value: Any) -> tuple[np.ndarray, int]:
        if isinstance(value, bool | int | float | list | tuple):
            try:
                value = np.asarray(value)
            except ValueError as err:
                raise BadObservation(f"{key!r}: not a numeric vector ({err})") from err
        if not isinstance(value, np.ndarray | np.generic):
            raise BadObservation(f"{key!r} must be a numeric vector, got {_describe(value)}")
        arr = np.asarray(value)
        if arr.dtype.kind not in "biuf":
            raise BadObservation(f"{key!r} must be a numeric vector, got {_describe(arr)}")
        if arr.ndim > 1:
            raise BadObservation(f"{key!r} must be a vector, got shape {list(arr.shape)}")
        want = self.widths.get(key)
        if want is not None and arr.size != want:
            raise BadObservation(f"{key!r} must hold {want} values, got {arr.size}")
        if arr.dtype.kind == "f" and not np.isfinite(arr).all():
            raise BadObservation(f"{key!r} holds NaN or infinite values")
        return arr, int(arr.size)

    @staticmethod
    def _image(key: str, value: Any, previous: Mapping[str, np.ndarray] | None) -> np.ndarray:
        ok = (isinstance(value, np.ndarray) and value.dtype == np.uint8 and value.ndim == 3
              and value.shape[2] == 3 and value.shape[0] > 0 and value.shape[1] > 0)
        if not ok:
            raise BadObservation(f"{key!r} must be a uint8 image [H, W, 3], got "
                                 f"{_describe(value)}")
        if previous is not None and key in previous and previous[key].shape != value.shape:
            before = "x".join(map(str, previous[key].shape))
            now = "x".join(map(str, value.shape))
            raise BadObservation(
                f"{key!r} is {now}, the earlier frames of this episode are {before} (send "
                f'"{RESET_KEY}": true to start a new episode)'
            )
        return value
