"""The modality weights: COLLAGE's per task with ρ against single-modality success,
COLLAGE+T's, and why they are what they are (scores against T, one-hot/uniform warnings)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from collage.experiment.report.format import _fmt_num, _fmt_weight, _label, fmt_rho
from collage.experiment.report.tables import Cell, Table, table
from collage.experiment.results import (
    RunResults,
    TaskWeights,
)
from collage.experiment.stats import (
    Statistics,
    WeightRank,
)
from collage.weighting import SPREAD_LARGEST, temperature_for


def weights_by_task(
    results: RunResults, method: str = "collage"
) -> tuple[list[str], list[str], np.ndarray]:
    """(tasks, modalities, [tasks, modalities] weights averaged over seeds) of one
    weighted method ("collage", or "collage-fallback" whose candidates include D_target)."""
    mine = [w for w in results.weights if w.method == method]
    tasks = [t for t in results.tasks if any(w.task == t for w in mine)]
    mods: list[str] = []
    for w in mine:
        mods += [m for m in w.weights if m not in mods]
    mat = np.zeros((len(tasks), len(mods)))
    for i, t in enumerate(tasks):
        rows = [w for w in mine if w.task == t]
        for j, m in enumerate(mods):
            mat[i, j] = float(np.mean([w.weights.get(m, 0.0) for w in rows]))
    return tasks, mods, mat


FALLBACK = "collage-fallback"


FALLBACK_CAPTION = (
    "Beyond the paper: the softmax also scores D_target alone (w_target), on held-out "
    "target demonstrations (leave-one-out); a large w_target means no retrieved set "
    "explained the target better than the target's own other demonstrations."
)


def weights_caption(results: RunResults, stats: Statistics) -> str:
    return (
        "ρ: Spearman rank correlation, over the modalities, between COLLAGE's weights and "
        "the success rate (mean over seeds) of the method trained on that modality's "
        "retrieved set alone; ties get average ranks; undefined, not 0, when fewer than 3 "
        "modalities pair up or either side is constant. ρ near +1: the high weights went "
        "to the modalities that work best alone. On a task without their rollouts, ρ is "
        "against their held-out log-likelihood (offline evaluation), and says so."
    )


def _rank(stats: Statistics, task: str) -> WeightRank | None:
    return next((w for w in stats.spearman if w.task == task), None)


def weights_table(results: RunResults, stats: Statistics) -> Table:
    """COLLAGE's weights per task (mean over seeds) with ρ against single-modality success."""
    tasks, mods, mat = weights_by_task(results)
    return table(
        ["Task", *(Cell("w", sub=m) for m in mods), "ρ (weights, success)"],
        [
            [t, *(_fmt_weight(x) for x in mat[i]), fmt_rho(_rank(stats, t), mods)]
            for i, t in enumerate(tasks)
        ],
        title="Modality weights (COLLAGE)",
        caption=weights_caption(results, stats),
    )


def fallback_table(results: RunResults) -> Table:
    """COLLAGE+T's weights, D_target among the candidates."""
    tasks, mods, mat = weights_by_task(results, FALLBACK)
    return table(
        ["Task", *(Cell("w", sub=m) for m in mods)],
        [[t, *(_fmt_weight(x) for x in mat[i])] for i, t in enumerate(tasks)],
        title=f"Weights with the candidate D_target ({_label(FALLBACK)})",
        caption=FALLBACK_CAPTION,
    )


ONE_HOT = 0.99  # the largest weight above this: the softmax picked one set


UNIFORM = 0.02  # every weight within this of each other: the softmax picked none


@dataclass(frozen=True)
class WeightReading:
    """One weighted method's weights on one task against their scores S_f and T."""

    weights: TaskWeights
    spread: float | None  # (max S − min S) / T; None without scores or T
    warning: str  # "" when the weights are neither one-hot nor uniform


def read_weights(w: TaskWeights) -> WeightReading:
    """The spread of the scores against T and, for one-hot or uniform weights, a warning
    naming the T at which the largest weight would be `SPREAD_LARGEST` (weighting)."""
    mods = [m for m in w.weights if m in w.scores]
    scores = [float(w.scores[m]) for m in mods]
    t = w.temperature
    spread = (max(scores) - min(scores)) / t if scores and t > 0 else None
    ws = [float(x) for x in w.weights.values()]
    if len(ws) < 2:
        return WeightReading(w, spread, "")
    if max(ws) > ONE_HOT:
        kind = f"one-hot (w_{max(w.weights, key=lambda m: w.weights[m])} = {max(ws):.3f})"
    elif max(ws) - min(ws) <= UNIFORM:
        kind = f"uniform (every weight within {UNIFORM} of the others)"
    else:
        return WeightReading(w, spread, "")
    if len(scores) < len(ws) or t <= 0:
        return WeightReading(w, spread, f"weights {kind}; no scores recorded to suggest a T")
    suggested = temperature_for(scores)
    at = f"the scores' spread/T = {spread:.3g} at T = {t:g}" if spread is not None else ""
    if suggested is None:
        return WeightReading(
            w,
            spread,
            f"weights {kind}: {at}; the best scores are tied, so no temperature spreads them",
        )
    return WeightReading(
        w,
        spread,
        (
            f"weights {kind}: {at}; T ≈ {suggested:.3g} would make the largest weight "
            f"{SPREAD_LARGEST} ([weighting].temperature; spread/T = 1 at T = "
            f"{spread * t:.3g})"
        ),
    )


def _score_unit(w: TaskWeights) -> str:
    """What S is: "log-likelihood summed over 4 action dims, mean over target pairs"."""
    dims = (
        f"summed over {w.action_dim} action dim{'' if w.action_dim == 1 else 's'}"
        if w.action_dim
        else "summed over the action dims"
    )
    if w.score_scale == "per-dimension":
        dims = f"per action dim (summed over {w.action_dim}, divided by {w.action_dim})"
    pairs = {"mean": ", mean over target pairs", "sum": ", summed over target pairs"}
    return f"log-likelihood {dims}{pairs.get(w.reduction, '')}"


WEIGHTS_EXPLAINED_CAPTION = (
    "Each set's reference score S_f (its reference policy's log-likelihood of the target's "
    "actions, in raw action units: summed over the action dimensions, so it grows with "
    "them) beside its weight w_f = softmax(S / T). Spread/T = (max S − min S) / T: near 0 "
    f"the weights are uniform, above ~5 one-hot. Warned: one-hot (largest > {ONE_HOT}) or "
    f"uniform (all within {UNIFORM}); the suggested T is the one at which the largest "
    f"weight would be {SPREAD_LARGEST} (one set ahead, the others still drawn)."
)


def weights_explained_rows(results: RunResults) -> tuple[list[str], list[list[str]]]:
    """(header, rows): per weighted method × task × seed, "w (S)" per set, the spread, T,
    what S is, the warning (plain text)."""
    mods: list[str] = []
    for w in results.weights:
        mods += [m for m in w.weights if m not in mods]
    header = ["Task", "Method", *(f"w ({m}: S)" for m in mods), "spread/T", "T", "S", "warning"]
    rows = []
    for w in results.weights:
        r = read_weights(w)
        cells = [
            (
                f"{_fmt_weight(float(w.weights[m]))} ({_fmt_num(float(w.scores[m]))})"
                if m in w.scores
                else _fmt_weight(float(w.weights[m]))
            )
            if m in w.weights
            else "–"
            for m in mods
        ]
        rows.append(
            [
                w.task,
                _label(w.method),
                *cells,
                _fmt_num(r.spread),
                f"{w.temperature:g}" if w.temperature else "–",
                _score_unit(w),
                r.warning or "–",
            ]
        )
    return header, rows


def weight_warnings(results: RunResults) -> list[str]:
    return [
        f"{w.task} / {_label(w.method)}: {r.warning}"
        for w in results.weights
        if (r := read_weights(w)).warning
    ]


def weights_explained_table(results: RunResults) -> Table:
    """Each weight beside its score, the spread against T, and the warnings."""
    header, rows = weights_explained_rows(results)
    return table(
        header,
        rows,
        title="Why the weights are what they are",
        caption=WEIGHTS_EXPLAINED_CAPTION,
        notes=[f"Warning: {w}" for w in weight_warnings(results)],
    )
