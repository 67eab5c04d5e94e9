"""The methods of the paper's Table 1 (and Table 3's `visual-k400`), each a named entry.

A method is a recipe for a training set: which retrieved sets it uses (sets of modalities
from `collage.modalities`) and how a batch is drawn from them and the target
demonstrations (a mixing from `collage.policy.mixing`). NA-Fusion and COLLAGE fuse the
config's `[run].fuse` modalities (default: the paper's four). The runner turns recipes
into stages; nothing here knows how retrieval or training is done. A config names
methods by these names and nothing translates them.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType

from collage.errors import UserError
from collage.modalities import FUSED, MODALITIES
from collage.policy.mixing import MIXINGS


@dataclass(frozen=True)
class RetrievedSet:
    """One retrieved set: a modality's retrieval with K scaled by `k_scale`."""

    name: str
    modality: str
    k_scale: int = 1

    @property
    def budget_from(self) -> RetrievedSet | None:
        """The set whose frame count is this one's budget (trajectory-level language)."""
        src = MODALITIES[self.modality].budget_from
        return None if src is None else RetrievedSet(src, src, self.k_scale)


# A method's `sets` may be this marker: the modalities the config fuses.
FUSE = "<fused>"


@dataclass(frozen=True)
class Method:
    name: str
    label: str
    description: str
    mixing: str
    sets: tuple[RetrievedSet, ...] | str = ()
    # The weights also score D_target alone (leave-one-out): COLLAGE can fall back to the
    # target demonstrations when no retrieved set explains them (beyond the paper).
    target_candidate: bool = False

    def __post_init__(self) -> None:
        if self.mixing not in MIXINGS:
            raise ValueError(f"method {self.name}: unknown mixing {self.mixing!r}")
        if MIXINGS[self.mixing].uses_sets and not self.sets:
            raise ValueError(f"method {self.name}: {self.mixing} needs retrieved sets")

    @property
    def needs_weights(self) -> bool:
        return MIXINGS[self.mixing].weighted

    def retrieved_sets(self, fuse: Sequence[str] = FUSED) -> tuple[RetrievedSet, ...]:
        if self.sets == FUSE:
            return tuple(RetrievedSet(m, m) for m in fuse)
        assert not isinstance(self.sets, str)
        return self.sets

    def modalities(self, fuse: Sequence[str] = FUSED) -> tuple[str, ...]:
        """Every modality the method's data comes from (budget sources included)."""
        out: list[str] = []
        for s in self.retrieved_sets(fuse):
            src = s.budget_from
            out += [*([src.modality] if src else []), s.modality]
        return tuple(dict.fromkeys(out))


def _one(modality: str) -> tuple[RetrievedSet, ...]:
    return (RetrievedSet(modality, modality),)


_ENTRIES = (
    Method("bc", "BC", "target demonstrations only", "target"),
    Method("mt", "MT", "multi-task: target ∪ the whole prior", "prior"),
    Method("br", "BR", "Behavior Retrieval: per-state, state-action VAE", "union", _one("br")),
    Method("fr", "FR", "FlowRetrieval: per-state, optical-flow VAE", "union", _one("fr")),
    Method("visual", "Visual", "STRAP: S-DTW sub-trajectories, visual", "union",
           _one("visual")),
    Method("motion", "Motion", "S-DTW sub-trajectories, optical flow", "union", _one("motion")),
    Method("shape", "Shape", "S-DTW sub-trajectories, point clouds", "union", _one("shape")),
    Method("language", "Language", "trajectory level, instruction", "union", _one("language")),
    Method("na-fusion", "NA-Fusion",
           "uniform over every fused modality's retrieved set and the target", "union", FUSE),
    Method("collage", "COLLAGE", "adaptive modality weights over the fused modalities",
           "weighted", FUSE),
    Method("collage-fallback", "COLLAGE+T",
           "COLLAGE with D_target alone as one more candidate, scored leave-one-out",
           "weighted", FUSE, target_candidate=True),
    # Table 3: one modality with COLLAGE's total budget (4 × K).
    Method("visual-k400", "Visual (4K)",
           "visual only, with COLLAGE's total retrieval budget (4 × K)", "union",
           (RetrievedSet("visual-k400", "visual", k_scale=len(FUSED)),)),
)

# A read-only view: the registry is a constant, not shared mutable state.
METHODS: Mapping[str, Method] = MappingProxyType({m.name: m for m in _ENTRIES})


def get_method(name: str) -> Method:
    try:
        return METHODS[name]
    except KeyError:
        raise UserError(f"unknown method {name!r} (known: {', '.join(METHODS)})") from None


def retrieved_sets_for(methods: Sequence[Method], fuse: Sequence[str]) -> list[RetrievedSet]:
    """The retrieved sets the methods need, with the sets their budgets come from, in order."""
    out: dict[str, RetrievedSet] = {}
    for method in methods:
        for s in method.retrieved_sets(fuse):
            src = s.budget_from
            if src is not None:
                out.setdefault(src.name, src)
            out.setdefault(s.name, s)
    return list(out.values())
