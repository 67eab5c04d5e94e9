"""Where each exported episode comes from: dataset, episode, span, modality, cost, rank.

A retrieved set's episode is one match (written by `collage.retrieval.materialize`): its
attrs name the prior episode and span (prior_episode, prior_start, prior_end) and carry the
match's cost and rank; a match table, when given, is paired with the set's episodes in
order (one episode per match) and checked against those attrs. Whole episodes (the target,
the prior) span their provenance range, else the whole episode.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

from collage.errors import UserError

if TYPE_CHECKING:
    from collage.data.episode import Episode
    from collage.export.mixture import Mixture
    from collage.retrieval.matches import Match


@dataclass(frozen=True)
class EpisodeProvenance:
    """One exported episode's origin (and its sampling weight)."""

    dataset: str  # "target", a retrieved set's name, or "prior"
    dataset_path: str  # the file or folder the exported episode was read from
    episode_key: str  # its key in that dataset
    source: str  # the original file (for a retrieved window: the prior's)
    source_episode: str  # the original episode's key (a window's prior episode)
    span_start: int  # [span_start, span_end) in the original episode (a window: the match)
    span_end: int
    modality: str  # the retrieved set's modality, or "target" / "prior"
    cost: float | None  # the match's cost (retrieved windows), else None
    rank: int | None  # the match's rank within its target segment, else None
    target_episode: str | None  # the target episode/segment the match answers
    seg_start: int | None
    seg_end: int | None
    weight: float  # probability of drawing an anchor frame of this episode
    anchor_start: int  # the frames that anchor windows, within the exported episode
    anchor_end: int
    length: int

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _opt_float(value: Any) -> float | None:
    if value is None:
        return None
    v = float(value)
    return None if math.isnan(v) else v


def _opt_int(value: Any) -> int | None:
    return None if value is None else int(value)


def _check_match(ep: Episode, m: Match, where: str) -> None:
    a = ep.attrs
    if "prior_episode" not in a:
        return
    have = (str(a["prior_episode"]), int(a["prior_start"]), int(a["prior_end"]))
    want = (m.episode_key, m.start, m.end)
    if have != want:
        raise UserError(
            f"{where}: episode {ep.key!r} is prior episode {have[0]!r} [{have[1]}:{have[2]}], "
            f"but the match table's row for it says {want[0]!r} [{want[1]}:{want[2]}] (was the "
            "table made for another set?)"
        )


def _pair_matches(
    mixture: Mixture, matches: Mapping[str, Sequence[Match]] | None
) -> dict[int, Sequence[Match]]:
    """Match rows per dataset index, checked for count."""
    if not matches:
        return {}
    out: dict[int, Sequence[Match]] = {}
    for name, rows in matches.items():
        if name not in mixture.names:
            raise UserError(
                f"matches: no exported set named {name!r} (exported: {', '.join(mixture.names)})"
            )
        d = mixture.names.index(name)
        n = len(mixture.datasets[d])
        if len(rows) != n:
            raise UserError(
                f"matches[{name!r}]: {len(rows)} rows for a set of {n} episodes "
                "(one match per materialised episode is expected)"
            )
        out[d] = rows
    return out


def episode_provenance(
    ep: Episode, mixture: Mixture, i: int, match: Match | None
) -> EpisodeProvenance:
    """The provenance of exported episode `i` (already read as `ep`)."""
    e = mixture.episodes[i]
    name = mixture.names[e.dataset]
    ds = mixture.datasets[e.dataset]
    a = ep.attrs
    prov = ep.provenance
    retrieved = name not in ("target", "prior")
    if retrieved and match is not None:
        _check_match(ep, match, ds.path or name)
        source_episode, start, end = match.episode_key, match.start, match.end
    elif "prior_episode" in a:
        source_episode, start, end = (
            str(a["prior_episode"]),
            int(a["prior_start"]),
            int(a["prior_end"]),
        )
    else:
        source_episode = prov.episode_key if prov else ep.key
        start = prov.start if prov else 0
        end = prov.end if prov and prov.end is not None else start + len(ep)
    modality = name
    if retrieved and match is not None:
        modality = match.modality
    elif retrieved and isinstance(a.get("modality"), str):
        modality = a["modality"]
    src = match
    return EpisodeProvenance(
        dataset=name,
        dataset_path=ds.path,
        episode_key=ep.key,
        source=prov.source if prov else ds.path,
        source_episode=source_episode,
        span_start=int(start),
        span_end=int(end),
        modality=modality,
        cost=_opt_float(src.cost if src else a.get("cost")) if retrieved else None,
        rank=_opt_int(src.rank if src else a.get("rank")) if retrieved else None,
        target_episode=(src.target_episode if src else a.get("target_episode"))
        if retrieved
        else None,
        seg_start=_opt_int(src.seg_start if src else a.get("seg_start")) if retrieved else None,
        seg_end=_opt_int(src.seg_end if src else a.get("seg_end")) if retrieved else None,
        weight=e.weight,
        anchor_start=e.anchor_start,
        anchor_end=e.anchor_end,
        length=e.length,
    )


class ProvenanceBuilder:
    """Provenance for each exported episode in turn, pairing match rows with set episodes."""

    def __init__(self, mixture: Mixture, matches: Mapping[str, Sequence[Match]] | None) -> None:
        self.mixture = mixture
        self.rows = _pair_matches(mixture, matches)
        self.records: list[EpisodeProvenance] = []

    def add(self, i: int, ep: Episode) -> EpisodeProvenance:
        e = self.mixture.episodes[i]
        rows = self.rows.get(e.dataset)
        rec = episode_provenance(ep, self.mixture, i, rows[e.index] if rows else None)
        self.records.append(rec)
        return rec
