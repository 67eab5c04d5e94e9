"""The training mixture as exact per-frame sampling probabilities.

The method's sampler (`collage.policy.sampler.MixtureSampler`, groups built by
`collage.policy.train.assemble`) draws group g with probability w_g / Σw, then an anchor
frame uniformly among the group's anchors. So anchor frame t is drawn with probability

    p(t) = Σ_{g ∋ t} (w_g / Σw) / |anchors(g)|

Groups are unions of whole datasets' anchor frames (weighted: [target, set_f] per set, plus
[target] alone with a "target" weight; unweighted: one group over every dataset the mixing
draws from), so every anchor frame of one dataset has the same p(t): the per-frame weights
are uniform over an episode's anchor frames and zero on its padding frames (the history and
future actions a retrieved window reads, see `collage.policy.windows.anchor_range`). Hence
the two-level recipe — episode e with probability W_e = Σ_{t∈e} p(t), then a frame uniformly
among e's anchor frames — is exactly the same distribution; `Mixture.check` verifies it.

The exported frame order is the method's store order (`build_store` over
`Mixing.datasets(...)`: the target first, then the sets or the prior, episodes in order,
empty episodes left out), so exported frame i is the method's global frame i.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from collage.errors import UserError
from collage.policy.mixing import MIXINGS
from collage.policy.windows import anchor_range

if TYPE_CHECKING:
    from collage.data.episode import Dataset

TARGET = "target"
PRIOR = "prior"


@dataclass(frozen=True)
class Group:
    """One sampler group: its name, normalised weight, the datasets it covers (indices into
    `Mixture.names`) and how many anchor frames it has."""

    name: str
    weight: float
    sources: tuple[int, ...]
    n_anchors: int


@dataclass(frozen=True)
class ExportedEpisode:
    """One exported episode: where it comes from and where its frames go."""

    dataset: int  # index into Mixture.names / Mixture.datasets
    index: int  # episode index within that dataset
    length: int
    start: int  # its first frame in the export (the method's global frame index)
    anchor_start: int  # anchor frames [anchor_start, anchor_end) within the episode
    anchor_end: int
    frame_weight: float  # p(t) of each of its anchor frames

    @property
    def n_anchors(self) -> int:
        return self.anchor_end - self.anchor_start

    @property
    def weight(self) -> float:
        """Probability of drawing an anchor frame of this episode (Σ over its frames)."""
        return self.frame_weight * self.n_anchors

    def frame_weights(self) -> np.ndarray:
        """[length] float64: p(t) on anchor frames, 0 on padding frames."""
        w = np.zeros(self.length, np.float64)
        w[self.anchor_start : self.anchor_end] = self.frame_weight
        return w


@dataclass(frozen=True)
class Mixture:
    """What an export holds: the datasets in store order, the groups, the episodes."""

    mixing: str
    names: tuple[str, ...]  # per dataset: "target", a set's name or "prior"
    datasets: tuple[Dataset, ...]
    groups: tuple[Group, ...]
    episodes: tuple[ExportedEpisode, ...]
    skipped: tuple[tuple[int, int], ...]  # (dataset, episode) of empty episodes, left out

    @property
    def n_frames(self) -> int:
        return sum(e.length for e in self.episodes)

    def frame_weights(self) -> np.ndarray:
        """[n_frames] float64, in export order; sums to 1."""
        if not self.episodes:
            return np.zeros(0, np.float64)
        return np.concatenate([e.frame_weights() for e in self.episodes])

    def episode_weights(self) -> np.ndarray:
        return np.asarray([e.weight for e in self.episodes], np.float64)

    def group_anchors(self) -> list[np.ndarray]:
        """Each group's anchor frames (export indices), as the method's sampler holds them."""
        out = []
        for g in self.groups:
            parts = [
                np.arange(e.start + e.anchor_start, e.start + e.anchor_end)
                for e in self.episodes
                if e.dataset in g.sources
            ]
            out.append(np.concatenate(parts) if parts else np.zeros(0, np.int64))
        return out

    def check(self) -> float:
        """Verify the weights; return the largest deviation of Σ p from 1.

        The two-level recipe is exact by construction (one p(t) per episode); this checks
        the sum and that every positive-weight group has anchors.
        """
        for g in self.groups:
            if g.weight > 0 and g.n_anchors == 0:
                raise UserError(f"group {g.name!r} has weight {g.weight:g} but no anchor frames")
        total = float(self.episode_weights().sum())
        dev = abs(total - 1.0)
        if dev > 1e-9:
            raise AssertionError(f"sampling weights sum to {total!r}, not 1")
        return dev


def _check_names(sets: Mapping[str, Dataset]) -> None:
    for name in sets:
        if not name or name in (TARGET, PRIOR):
            raise UserError(
                f"retrieved set name {name!r}: names must be non-empty and not "
                f"{TARGET!r} or {PRIOR!r} (those name the target and the prior)"
            )


def _group_specs(
    mixing: str, set_names: Sequence[str], weights: Mapping[str, float] | None, n_datasets: int
) -> list[tuple[str, float, tuple[int, ...]]]:
    """(name, raw weight, dataset indices) per group (`Mixing.groups`, as the trainer
    builds them), after checking the weights."""
    mix = MIXINGS[mixing]
    w = dict(weights or {})
    for name, value in w.items():
        if not isinstance(value, int | float) or not np.isfinite(value) or value < 0:
            raise UserError(f"weights[{name!r}] = {value!r}: weights must be finite and >= 0")
    if not mix.weighted:
        if w:
            raise UserError(
                f"mixing {mixing!r} draws uniformly; weights apply to a weighted "
                f"mixing only (got {', '.join(sorted(w))})"
            )
        return mix.groups([], 0.0, n_datasets)
    unknown = sorted(set(w) - set(set_names) - {TARGET})
    if unknown:
        raise UserError(
            f"weights: no retrieved set named {', '.join(unknown)} (sets: "
            f"{', '.join(set_names) or 'none'}; 'target' weighs D_target alone)"
        )
    missing = [n for n in set_names if n not in w]
    if missing:
        raise UserError(
            f"weights: mixing {mixing!r} needs a weight per retrieved set; none for "
            f"{', '.join(missing)}"
        )
    specs = mix.groups([(n, w[n]) for n in set_names], w.get(TARGET, 0.0), n_datasets)
    if not specs or sum(s[1] for s in specs) <= 0:
        raise UserError(f"weights: mixing {mixing!r} needs a positive weight on some set")
    return specs


def plan_mixture(
    target: Dataset,
    sets: Mapping[str, Dataset],
    mixing: str,
    weights: Mapping[str, float] | None = None,
    *,
    prior: Dataset | None = None,
) -> Mixture:
    """The datasets, groups and per-episode weights of `mixing` (reads each episode's length
    and padding attrs; no pixels)."""
    if mixing not in MIXINGS:
        raise UserError(f"mixing {mixing!r}: unknown (choices: {', '.join(MIXINGS)})")
    mix = MIXINGS[mixing]
    _check_names(sets)
    if mix.uses_prior and prior is None:
        raise UserError(f"mixing {mixing!r} draws from the whole prior: pass the prior dataset")
    if mix.uses_sets and not sets and not (weights or {}).get(TARGET):
        raise UserError(f"mixing {mixing!r} draws from retrieved sets: none given")
    set_names = list(sets) if mix.uses_sets else []
    datasets = mix.datasets(target, [sets[n] for n in set_names], prior)
    by_id = {id(target): TARGET, id(prior): PRIOR, **{id(sets[n]): n for n in set_names}}
    names = [by_id.get(id(d), f"dataset_{i}") for i, d in enumerate(datasets)]
    if not mix.weighted:
        set_names = []
    specs = _group_specs(mixing, set_names, weights, len(datasets))

    lengths: list[list[tuple[int, int, int]]] = []  # per dataset: (length, lo, hi)
    for ds in datasets:
        rows = []
        for ep in ds:
            t = len(ep)
            lo, hi = anchor_range(ep) if t else (0, 0)
            rows.append((t, lo, hi))
        lengths.append(rows)
    anchors = [sum(hi - lo for t, lo, hi in rows if t) for rows in lengths]

    raw = np.asarray([s[1] for s in specs], np.float64)
    norm = raw / raw.sum()  # as MixtureSampler normalises
    groups = tuple(
        Group(name, float(norm[i]), src, sum(anchors[d] for d in src))
        for i, (name, _, src) in enumerate(specs)
    )
    p_dataset = np.zeros(len(datasets), np.float64)
    for g in groups:
        for d in g.sources:
            if g.n_anchors:
                p_dataset[d] += g.weight / g.n_anchors
    episodes, skipped, start = [], [], 0
    for d, rows in enumerate(lengths):
        for j, (t, lo, hi) in enumerate(rows):
            if t == 0:
                skipped.append((d, j))
                continue
            episodes.append(ExportedEpisode(d, j, t, start, lo, hi, float(p_dataset[d])))
            start += t
    if not episodes:
        raise UserError("nothing to export: every episode is empty")
    out = Mixture(mixing, tuple(names), tuple(datasets), groups, tuple(episodes), tuple(skipped))
    out.check()
    return out
