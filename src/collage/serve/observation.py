"""An observation received over the wire, checked against what the policy reads.

The checks themselves are the policy's interface's (collage.policy.interface: every key
present, shapes and dtypes as the checkpoint recorded, finite values, camera resolution);
the server checks each request before it reaches the model, so the client hears which key
is wrong, what was expected and what came, and adds a camera's frame size unchanged within
an episode (the frames of a window are stacked).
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


@dataclass(frozen=True)
class ObservationSpec:
    """What an observation must hold for one policy: its interface (the checkpoint's,
    collage.policy.interface), checked there; the server adds only what is about a stream
    of requests (a camera's frame size constant within an episode)."""

    lowdim_keys: tuple[str, ...]
    lowdim_dim: int
    cameras: tuple[str, ...]
    interface: Mapping[str, Any] = field(default_factory=dict)

    @classmethod
    def of(cls, policy: Any) -> ObservationSpec:
        """The spec of a `CheckpointPolicy` (anything with `.spec`, `.cameras` and
        `.interface`)."""
        from collage.policy.interface import minimal_interface

        interface = getattr(policy, "interface", None) or minimal_interface(policy.spec)
        return cls(
            tuple(policy.spec.model.obs_keys),
            int(policy.spec.lowdim_dim),
            tuple(policy.cameras),
            interface,
        )

    @property
    def widths(self) -> dict[str, int]:
        """Each low-dim key's width, where the checkpoint recorded its shape."""
        shapes = self.interface.get("observation") or {}
        return {k: int(np.prod(v["shape"])) for k, v in shapes.items() if k in self.lowdim_keys}

    @property
    def keys(self) -> tuple[str, ...]:
        return (*self.lowdim_keys, *(f"image/{c}" for c in self.cameras))

    def check(
        self, obs: Any, previous: Mapping[str, np.ndarray] | None = None
    ) -> dict[str, np.ndarray]:
        """The entries of `obs` the policy reads, as arrays; `previous` is the episode's last
        observation (its frame sizes must match). Raises `BadObservation`."""
        from collage.policy.interface import ObservationError, check_observation

        if not isinstance(obs, Mapping):
            raise BadObservation(
                f"an observation must be a map of names to arrays, got {type(obs).__name__}"
            )
        entries = {k: v for k, v in obs.items() if k not in RESERVED_KEYS}
        try:
            check_observation(self.interface, entries, lowdim_width=self.lowdim_dim)
        except ObservationError as err:  # "bad observation: ..." says it is the observation
            raise BadObservation(str(err).removeprefix("observation: ")) from None
        out = {k: np.asarray(obs[k]) for k in self.keys}
        for cam in self.cameras:
            key = f"image/{cam}"
            if previous is not None and key in previous and previous[key].shape != out[key].shape:
                before = "x".join(map(str, previous[key].shape))
                now = "x".join(map(str, out[key].shape))
                raise BadObservation(
                    f"{key!r} is {now}, the earlier frames of this episode are {before} (send "
                    f'"{RESET_KEY}": true to start a new episode)'
                )
        return out
