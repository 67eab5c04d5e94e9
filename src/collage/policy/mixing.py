"""The registry of training mixings: how a batch is drawn from the target and other data.

  target    D_target only (BC)
  prior     D_target ∪ D_prior, uniform over windows (multi-task)
  union     D_target ∪ every retrieved set, uniform (single modality, BR, FR, NA-Fusion)
  weighted  modality f with probability w_f, then uniform over D_retrieved^f ∪ D_target
            (COLLAGE; w from the reference policies)

`collage train --mode`, the policy's `[data].mode` and the experiment's methods all name
mixings from this table; `collage.policy.train.assemble` implements them.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType


@dataclass(frozen=True)
class Mixing:
    name: str
    description: str
    uses_sets: bool  # draws from retrieved sets
    uses_prior: bool  # draws from the whole prior
    weighted: bool  # needs one weight per retrieved set


_ENTRIES = (
    Mixing("target", "the target demonstrations only", False, False, False),
    Mixing("prior", "target and the whole prior, uniform", False, True, False),
    Mixing("union", "target and every retrieved set, uniform", True, False, False),
    Mixing("weighted", "retrieved set f with probability w_f, then uniform over it and the "
           "target", True, False, True),
)
MIXINGS: Mapping[str, Mixing] = MappingProxyType({m.name: m for m in _ENTRIES})
