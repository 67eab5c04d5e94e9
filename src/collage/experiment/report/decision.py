"""Which method to deploy per task and on the average, with the policy to serve and the
methods the run does not separate from the best."""

from __future__ import annotations

import numpy as np

from collage.experiment.report.format import (
    _fmt_score,
    _label,
    _names,
    _score_name,
)
from collage.experiment.report.tables import Table, table
from collage.experiment.results import (
    PolicyRef,
    RunResults,
)
from collage.experiment.stats import (
    AVERAGE,
    Ranking,
    Statistics,
)


def policy_for(results: RunResults, task: str, method: str) -> PolicyRef | None:
    """The policy to deploy of `method` on `task`: of its seeds, the one with the best
    own score (rollout success, else mean held-out log-likelihood); the first on a tie."""
    mine = [p for p in results.policies if p.task == task and p.method == method]
    if not mine:
        return None

    def own(p: PolicyRef) -> float:
        rates = [
            r.success_rate
            for r in results.evaluations
            if (r.task, r.method, r.seed) == (task, method, p.seed)
        ]
        lls = [
            r.log_likelihood
            for r in results.offline
            if (r.task, r.method, r.seed) == (task, method, p.seed)
        ]
        return float(np.mean(rates)) if rates else float(np.mean(lls)) if lls else 0.0

    return max(mine, key=own)  # max keeps the first of equals


def decision_caption(stats: Statistics) -> str:
    r = stats.rankings[0]
    pct = f"{100 * stats.confidence:.0f}%"
    return (
        f"Ranked by {_score_name(r.score)}, best first. A method is within the best's "
        f"interval when the {pct} {r.interval} bootstrap interval of the paired "
        "difference best − method holds 0 (or the two cannot be paired): the run does "
        "not separate it from the best."
    )


def _shown_rankings(stats: Statistics) -> list[Ranking]:
    """The rankings to show: the average only over several tasks (of one, it repeats it)."""
    several = sum(r.task != AVERAGE for r in stats.rankings) > 1
    return [r for r in stats.rankings if several or r.task != AVERAGE]


def decision_lines(results: RunResults, stats: Statistics) -> list[str]:
    """Per task: the method to deploy, its policy and the methods not separated from it;
    on the average: the best and those. Empty for a run with neither rollouts nor
    offline scores."""
    out = []
    for r in _shown_rankings(stats):
        if len(r.methods) > 1:
            rest = (
                f"{_names(r.within)} {'is' if len(r.within) == 1 else 'are'} within its interval"
                if r.within
                else "every other method is below it (separated)"
            )
        else:
            rest = "the only method with a score"
        if r.task == AVERAGE:
            out.append(f"{AVERAGE} over the targets: {_label(r.best)} best; {rest}")
            continue
        p = policy_for(results, r.task, r.best)
        where = f" ({p.checkpoint})" if p is not None else " (no final policy in this run)"
        out.append(f"{r.task}: deploy {_label(r.best)}{where}; {rest}")
    return out


_RANK_HEADER = ["Task", "Rank", "Method", "Score [interval]", "Best − method [interval]", "Verdict"]


def ranking_rows(stats: Statistics) -> list[list[str]]:
    """One row per task (and AVERAGE) × method, best first (plain text: escape for HTML)."""
    several = bool(stats.rankings) and stats.rankings[0].interval.startswith("seeds")
    rows = []
    for r in _shown_rankings(stats):
        for i, m in enumerate(r.methods):
            s = r.score
            cell = (
                f"{_fmt_score(s, r.means[i])} [{_fmt_score(s, r.los[i])}, "
                f"{_fmt_score(s, r.his[i])}]"
            )
            d = stats.ranking_difference(m, r.task)
            if i == 0:
                diff, verdict = "", "best"
            elif d is None or d.mean is None:
                diff, verdict = "–", f"within (not paired: {d.note if d else 'no record'})"
            else:
                lo, hi, _ = d.deciding(several)
                diff = (
                    f"{_fmt_score(s, d.mean, True)} [{_fmt_score(s, lo, True)}, "
                    f"{_fmt_score(s, hi, True)}]"
                )
                verdict = "within (holds 0)" if m in r.within else "below (separated)"
            rows.append([r.task if i == 0 else "", str(i + 1), _label(m), cell, diff, verdict])
    return rows


def ranking_table(stats: Statistics) -> Table:
    return table(_RANK_HEADER, ranking_rows(stats))
