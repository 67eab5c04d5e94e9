"""The methods of the paper's Table 1 (and Table 3's `visual-k400`), each a named entry.

A method is a recipe for a training set: which retrieved sets it uses (sets of modalities
from `collage.modalities`) and how a batch is drawn from them and the target
demonstrations (a mixing from `collage.policy.mixing`). NA-Fusion and COLLAGE fuse the
config's `[run].fuse` modalities (default: the paper's four). Each modality with a
`method` description (collage.modalities) has its single-modality method, named like it:
its retrieved set and the target, uniformly. The runner turns recipes into stages;
nothing here knows how retrieval or training is done. A config names methods by these
names and nothing translates them.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass

from collage.modalities import FUSED, MODALITIES
from collage.policy.mixing import MIXINGS, Mixing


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
    # The modality this method evaluates alone (its single-modality method), if it is one.
    single: str = ""

    def __post_init__(self) -> None:
        if self.mixing not in MIXINGS:
            raise ValueError(f"method {self.name}: unknown mixing {self.mixing!r}")
        if MIXINGS[self.mixing].uses_sets and not self.sets:
            raise ValueError(f"method {self.name}: {self.mixing} needs retrieved sets")

    @property
    def mix(self) -> Mixing:
        return MIXINGS[self.mixing]

    @property
    def needs_weights(self) -> bool:
        return self.mix.weighted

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


def single_modality_method(modality: str) -> Method:
    """A modality's own method: its retrieved set and the target, uniformly."""
    m = MODALITIES[modality]
    return Method(m.name, m.label, m.method, "union", _one(m.name), single=m.name)


_HEAD = (
    Method("bc", "BC", "target demonstrations only", "target"),
    Method("mt", "MT", "multi-task: target ∪ the whole prior", "prior"),
)
_TAIL = (
    Method(
        "na-fusion",
        "NA-Fusion",
        "uniform over every fused modality's retrieved set and the target",
        "union",
        FUSE,
    ),
    Method(
        "collage",
        "COLLAGE",
        "adaptive modality weights over the fused modalities",
        "weighted",
        FUSE,
    ),
    Method(
        "collage-fallback",
        "COLLAGE+T",
        "COLLAGE with D_target alone as one more candidate, scored leave-one-out",
        "weighted",
        FUSE,
        target_candidate=True,
    ),
    # Table 3: one modality with COLLAGE's total budget (4 × K).
    Method(
        "visual-k400",
        "Visual (4K)",
        "visual only, with COLLAGE's total retrieval budget (4 × K)",
        "union",
        (RetrievedSet("visual-k400", "visual", k_scale=len(FUSED)),),
    ),
)
_REGISTERED: dict[str, Method] = {}


class _Methods(Mapping[str, Method]):
    """Every method: BC and MT, one per modality with a `method` (in the registry's
    order, registered modalities included), the fusions, then registered methods. A
    read-only live view: a modality registered later brings its method."""

    def _all(self) -> dict[str, Method]:
        single = [single_modality_method(m.name) for m in MODALITIES.values() if m.method]
        return {m.name: m for m in (*_HEAD, *single, *_TAIL, *_REGISTERED.values())}

    def __getitem__(self, name: str) -> Method:
        return self._all()[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._all())

    def __len__(self) -> int:
        return len(self._all())


METHODS: Mapping[str, Method] = _Methods()


def register_method(method: Method) -> Method:
    """Add a method (a baseline: its mixing and retrieved sets); `[run].methods` accepts it."""
    if method.name in METHODS:
        raise ValueError(f"method {method.name!r} is registered already")
    for s in method.retrieved_sets():
        if s.modality not in MODALITIES:
            raise ValueError(f"method {method.name}: unknown modality {s.modality!r}")
    _REGISTERED[method.name] = method
    return method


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
