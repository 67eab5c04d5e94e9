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

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from collage.data.episode import Dataset

# (target, retrieved sets, prior or None) -> the datasets one uniform draw covers.
Compose = Callable[["Dataset", Sequence["Dataset"], "Dataset | None"], Sequence["Dataset"]]


@dataclass(frozen=True)
class Mixing:
    name: str
    description: str
    uses_sets: bool  # draws from retrieved sets
    uses_prior: bool  # draws from the whole prior (the train stage gets it as an input)
    weighted: bool  # needs one weight per retrieved set
    # Unweighted mixings: the datasets drawn uniformly, when not the flags' default
    # (target ∪ prior with uses_prior, else target ∪ the sets with uses_sets, else target).
    compose: Compose | None = None

    @property
    def target_only(self) -> bool:
        """Trains on the target demonstrations alone (reads nothing from the prior)."""
        return not (self.uses_sets or self.uses_prior)

    def datasets(
        self, target: Dataset, retrieved: Sequence[Dataset], prior: Dataset | None
    ) -> list[Dataset]:
        """The datasets a batch is drawn from, the target first."""
        if self.compose is not None:
            return list(self.compose(target, retrieved, prior))
        if self.uses_prior:
            assert prior is not None
            return [target, prior]
        return [target, *retrieved] if self.uses_sets else [target]

    def groups(
        self, set_weights: Sequence[tuple[str, float]], target_weight: float, n_datasets: int
    ) -> list[tuple[str, float, tuple[int, ...]]]:
        """The sampler's groups as (name, weight, indices into `datasets(...)`), the one
        rule the trainer and the mixture export both follow. Weighted: set f with its
        weight over D_target ∪ set f (the target is dataset 0, the sets 1..), then D_target
        alone with `target_weight` where that is set (COLLAGE+T); else one uniform group
        over every dataset."""
        if self.weighted:
            out = [(n, float(w), (0, i + 1)) for i, (n, w) in enumerate(set_weights)]
            if target_weight:
                out.append(("target", float(target_weight), (0,)))
            return out
        label = (
            self.name
            if self.compose is not None
            else "union"
            if self.uses_sets
            else "target+prior"
            if self.uses_prior
            else "target"
        )
        return [(label, 1.0, tuple(range(n_datasets)))]


_ENTRIES = (
    Mixing("target", "the target demonstrations only", False, False, False),
    Mixing("prior", "target and the whole prior, uniform", False, True, False),
    Mixing("union", "target and every retrieved set, uniform", True, False, False),
    Mixing(
        "weighted",
        "retrieved set f with probability w_f, then uniform over it and the target",
        True,
        False,
        True,
    ),
)
_MIXINGS: dict[str, Mixing] = {m.name: m for m in _ENTRIES}
MIXINGS: Mapping[str, Mixing] = MappingProxyType(_MIXINGS)


def register_mixing(mixing: Mixing) -> Mixing:
    """Add a mixing (`collage train --mode` choices are fixed when the CLI loads; configs,
    methods and the trainer see it at once)."""
    if mixing.name in _MIXINGS:
        raise ValueError(f"mixing {mixing.name!r} is registered already")
    if mixing.weighted and mixing.compose is not None:
        raise ValueError(f"mixing {mixing.name}: a weighted mixing draws per set; no compose")
    _MIXINGS[mixing.name] = mixing
    return mixing
