"""The registry of retrieval kinds, and the one set of retrieval options with its defaults.

A retrieval kind turns target and prior embeddings into matches:
  sdtw      sub-trajectories: each target segment's best S-DTW matches in the prior (STRAP)
  language  whole demonstrations whose instruction is similar, within a frame budget
  state     per-state nearest neighbours of any target state (BR / FR)
  random    random prior windows, as many and as long as S-DTW's (the chance level)

`RetrievalOptions` is the experiment config's `[retrieval]` table and the defaults of
`collage retrieve`'s flags; `retrieve(kind, ...)` is what both the command and the
stage graph call, so there is one dispatch and one vocabulary.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import TYPE_CHECKING, Annotated, Any, Literal

from pydantic import Field

from collage.errors import UserError
from collage.modalities import RETRIEVAL_KIND_NAMES
from collage.settings import COUNT_MAX, settings

if TYPE_CHECKING:
    from collage.features.types import FrameEmbeddings
    from collage.retrieval.matches import Match
    from collage.retrieval.segment import TargetSegment


@settings
@dataclass(frozen=True)
class RetrievalOptions:
    """How matches are chosen: the config's `[retrieval]` table, and `collage retrieve`'s
    flags (generated from these fields; their descriptions are the flags' help)."""

    k: Annotated[
        int,
        Field(
            ge=1,
            le=COUNT_MAX,
            description=("Matches per modality, split evenly over the target's segments (K // n)."),
        ),
    ] = 100
    per_segment: Annotated[
        bool, Field(description=("k counts matches per target segment instead."))
    ] = False
    pattern: Annotated[
        Literal["strap", "symmetric"], Field(description=("S-DTW step pattern."))
    ] = "strap"
    metric: Annotated[
        Literal["euclidean", "sqeuclidean"], Field(description=("S-DTW frame cost."))
    ] = "euclidean"
    language_threshold: Annotated[
        float | None,
        Field(
            ge=-1.0,
            le=1.0,
            description=(
                "Language: cosine similarity threshold (default: the encoder's, 0.90 ada-002, "
                "0.70 MiniLM)."
            ),
        ),
    ] = None
    state_fraction: Annotated[
        float,
        Field(
            gt=0.0,
            le=1.0,
            description=("Per-state (BR, FR): fraction of prior states kept (FR: 1%)."),
        ),
    ] = 0.01
    prune_dims: Annotated[
        int | None,
        Field(
            ge=0,
            le=COUNT_MAX,
            description=(
                "S-DTW: exact lower-bound pruning via a PCA projection to this many dimensions "
                "(0: off; default: 64 for priors of at least 200k frames, else off)."
            ),
        ),
    ] = None


@dataclass(frozen=True)
class RetrievalInputs:
    """What any kind may read; each kind uses its part."""

    target: FrameEmbeddings
    prior: FrameEmbeddings
    prior_lengths: Sequence[int]
    segments: Sequence[TargetSegment] = ()
    budget: int = 0  # language: frames to retrieve
    modality: str = ""
    prior_dataset: str = ""
    backend: str = "numba"  # sdtw: "numba" (CPU) or "torch"
    device: str = "cpu"
    progress: bool = False
    projection: Any = None  # sdtw: a prebuilt prune.Projection of the prior (its own stage)


@dataclass(frozen=True)
class RetrievalKind:
    name: str
    description: str
    per_episode: bool  # matches whole demonstrations from one vector per episode
    needs_segments: bool
    needs_budget: bool
    # (inputs, options, notes): matches; each fallback taken appends one line to notes
    run: Callable[[RetrievalInputs, RetrievalOptions, list[str]], list[Match]]
    # The report previews its matches (windows of frames; single states are not shown).
    previewed: bool = True
    uses_device: bool = False  # runs on a torch device when given one (RetrievalInputs)
    # exact pruning by a projection of the prior ([retrieval].prune_dims; the run builds
    # it once per prior store, a stage of its own)
    prunable: bool = False
    # Bump when the kind's code changes which matches the same inputs give: the retrieve
    # stages of this kind (and all after them) get new keys; other kinds keep theirs.
    revision: int = 0


def backend_for(device: str) -> str:
    """The S-DTW backend of a device: the numba kernel on the CPU, torch on a GPU."""
    return "numba" if device == "cpu" else "torch"


def _sdtw(x: RetrievalInputs, o: RetrievalOptions, notes: list[str]) -> list[Match]:
    from collage.retrieval.engine import EngineOptions
    from collage.retrieval.sdtw import SDTWParams
    from collage.retrieval.subtraj import retrieve_subtrajectories

    return retrieve_subtrajectories(
        x.target,
        x.segments,
        x.prior,
        modality=x.modality,
        k=o.k,
        per_segment=o.per_segment,
        prior_dataset=x.prior_dataset,
        params=SDTWParams(pattern=o.pattern, metric=o.metric),
        options=EngineOptions(
            backend=x.backend, device=x.device, progress=x.progress, prune_dims=o.prune_dims
        ),
        notes=notes,
        projection=x.projection,
    )


def _language(x: RetrievalInputs, o: RetrievalOptions, notes: list[str]) -> list[Match]:
    from collage.retrieval.language import LanguageParams, default_threshold, retrieve_language

    threshold = o.language_threshold
    if threshold is None:
        threshold = default_threshold(x.target.encoder_id)
    return retrieve_language(
        x.target,
        x.prior,
        list(x.prior_lengths),
        x.budget,
        params=LanguageParams(threshold=threshold),
        modality=x.modality,
        prior_dataset=x.prior_dataset,
        notes=notes,
    )


def _state(x: RetrievalInputs, o: RetrievalOptions, notes: list[str]) -> list[Match]:
    from collage.retrieval.per_state import retrieve_states

    return retrieve_states(
        x.target,
        x.prior,
        fraction=o.state_fraction,
        modality=x.modality,
        prior_dataset=x.prior_dataset,
        progress=x.progress,
        notes=notes,
    )


def _random(x: RetrievalInputs, o: RetrievalOptions, notes: list[str]) -> list[Match]:
    from collage.retrieval.chance import retrieve_random

    return retrieve_random(
        x.target,
        x.segments,
        x.prior,
        modality=x.modality,
        k=o.k,
        per_segment=o.per_segment,
        prior_dataset=x.prior_dataset,
        notes=notes,
    )


_KINDS = (
    RetrievalKind(
        "sdtw",
        "sub-trajectories by subsequence DTW (STRAP)",
        False,
        True,
        False,
        _sdtw,
        uses_device=True,
        prunable=True,
    ),
    RetrievalKind(
        "language",
        "whole demonstrations with a similar instruction",
        True,
        False,
        True,
        _language,
        revision=1,  # windows tile the demos' phases (were centred)
    ),
    RetrievalKind(
        "state",
        "nearest prior states of any target state (BR, FR)",
        False,
        False,
        False,
        _state,
        previewed=False,
    ),
    RetrievalKind(
        "random",
        "random prior windows as long as the target's segments (chance)",
        False,
        True,
        False,
        _random,
    ),
)
RETRIEVAL_KINDS: Mapping[str, RetrievalKind] = MappingProxyType({k.name: k for k in _KINDS})
if tuple(RETRIEVAL_KINDS) != RETRIEVAL_KIND_NAMES:  # the vocabulary names what is here
    raise RuntimeError(
        f"collage.modalities.RETRIEVAL_KIND_NAMES {RETRIEVAL_KIND_NAMES} is not the kinds "
        f"of collage.retrieval.kinds {tuple(RETRIEVAL_KINDS)}"
    )


def retrieve(
    kind: str, inputs: RetrievalInputs, options: RetrievalOptions, notes: list[str] | None = None
) -> list[Match]:
    """Matches of one retrieval kind (the command's and the stage graph's one dispatch).
    `notes`, when given, receives one line per fallback the retrieval took (language
    below its threshold, fewer than K, a per-state budget cut through ties)."""
    if kind not in RETRIEVAL_KINDS:
        raise UserError(f"unknown retrieval kind {kind!r} (known: {', '.join(RETRIEVAL_KINDS)})")
    spec = RETRIEVAL_KINDS[kind]
    for name, emb in (("target", inputs.target), ("prior", inputs.prior)):
        if emb.per_episode != spec.per_episode:
            want = (
                "one embedding per episode (an instruction encoder)"
                if spec.per_episode
                else "per-frame embeddings"
            )
            raise UserError(
                f"retrieval {kind}: needs {want}; the {name} embeddings ({emb.encoder_id}) are not"
            )
    if spec.needs_budget and inputs.budget < 1:
        raise UserError(f"retrieval {kind}: needs a frame budget >= 1")
    return spec.run(inputs, options, [] if notes is None else notes)


def describe() -> dict[str, Any]:
    """Kind name → description (for help texts)."""
    return {k.name: k.description for k in _KINDS}
