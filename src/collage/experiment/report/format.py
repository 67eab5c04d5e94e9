"""How the report writes numbers, intervals, method names and plain tables (shared by
every section and both renderers)."""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence

from collage.experiment.methods import METHODS
from collage.experiment.results import (
    RunResults,
)
from collage.experiment.stats import (
    AVERAGE,
    CellStats,
    PairedDifference,
    PrecisionRank,
    Statistics,
    WeightRank,
    compute_statistics,
)


def statistics_of(results: RunResults) -> Statistics:
    """The statistics results.json carries, or (older files, unsaved results) computed."""
    return results.statistics if results.statistics is not None else compute_statistics(results)


def _label(method: str) -> str:
    return METHODS[method].label if method in METHODS else method


def sample_size(results: RunResults, stats: Statistics) -> tuple[tuple[int, ...], int | None]:
    """(seeds, rollouts per seed) most cells have: the n a table's caption states."""
    cells = [c for c in stats.cells if c.task != AVERAGE]
    common = Counter((c.seeds, c.rollouts_per_seed) for c in cells).most_common(1)
    if not common:
        return tuple(results.seeds), None
    return common[0][0]


def _seeds_text(seeds: Sequence[int]) -> str:
    return f"{len(seeds)} seed{'' if len(seeds) == 1 else 's'} ({', '.join(map(str, seeds))})"


def n_text(results: RunResults, stats: Statistics) -> str:
    """ "3 seeds (0, 1, 2) × 20 rollouts": what every cell's n is, unless it says otherwise."""
    seeds, per = sample_size(results, stats)
    return _seeds_text(seeds) + (f" × {per} rollouts" if per is not None else " × varying rollouts")


def _odd_n(results: RunResults, stats: Statistics, cell: CellStats) -> str:
    """ " (n = 1 × 20)" for a cell whose n differs from the caption's (a partial run)."""
    seeds, per = sample_size(results, stats)
    if cell.task == AVERAGE:  # its rollouts per seed are every task's
        return "" if cell.seeds == seeds else f" ({_seeds_text(cell.seeds)})"
    if (cell.seeds, cell.rollouts_per_seed) == (seeds, per):
        return ""
    return f" (n = {_seeds_text(cell.seeds)} × {cell.rollouts_per_seed or 'varying'})"


def fmt_cell(cell: CellStats | None) -> str:
    """ "mean ± std [lo, hi]" (one seed: "mean [lo, hi]"), percent with one decimal."""
    if cell is None:
        return "–"
    mean = f"{cell.mean:.1f} ± {cell.std:.1f}" if len(cell.seeds) > 1 else f"{cell.mean:.1f}"
    return f"{mean} [{cell.lo:.1f}, {cell.hi:.1f}]"


def fmt_difference(d: PairedDifference | None) -> str:
    """ "+12.5 [3.0, 22.5]" percentage points; "–" where it is undefined."""
    if d is None or d.mean is None or d.lo is None or d.hi is None:
        return "–"
    return f"{d.mean:+.1f} [{d.lo:+.1f}, {d.hi:+.1f}]"


def fmt_seeds_interval(lo: float | None, hi: float | None, signed: bool = True) -> str:
    if lo is None or hi is None:
        return "–"
    return f"[{lo:+.1f}, {hi:+.1f}]" if signed else f"[{lo:.1f}, {hi:.1f}]"


def _share(x: float | None) -> str:
    return "–" if x is None else f"{100 * x:.1f}%"


def fmt_precision_rho(r: PrecisionRank) -> str:
    if r.rho is None:
        return r.note or "undefined"
    return f"{r.rho:+.2f} (over {', '.join(r.modalities)})"


def _fmt_num(x: float | None, signed: bool = False) -> str:
    if x is None:
        return "–"
    return f"{x:+.3g}" if signed else f"{x:.3g}"


def _fmt_weight(x: float) -> str:
    return f"{x:.2f}" if math.isfinite(x) else "–"


def fmt_rho(w: WeightRank | None, columns: Sequence[str] = ()) -> str:
    """ "+0.80"; names the modalities it is over when they are not all the `columns`."""
    if w is None:
        return "–"
    if w.rho is None:
        return w.note or "undefined"
    over = "" if list(w.modalities) == list(columns) else f" (over {', '.join(w.modalities)})"
    against = "" if w.score == "success" else " (against held-out log-likelihood)"
    return f"{w.rho:+.2f}{over}{against}"


def _top_sources(counts: dict[str, int] | object, n: int = 3) -> str:
    items = sorted(dict(counts).items(), key=lambda kv: (-kv[1], kv[0]))  # type: ignore[call-overload]
    total = sum(v for _, v in items) or 1
    return ", ".join(f"{k} {100 * v / total:.0f}%" for k, v in items[:n])


SCORE_NAMES = {
    "success": "rollout success (%)",
    "log_likelihood": "held-out log-likelihood (offline evaluation, no rollouts; higher is better)",
}


def _score_name(score: str) -> str:
    return SCORE_NAMES.get(score, score)


def _fmt_score(score: str, x: float | None, signed: bool = False) -> str:
    if x is None:
        return "–"
    if score == "success":
        return f"{x:+.1f}" if signed else f"{x:.1f}"
    return _fmt_num(x, signed)


def _names(methods: Sequence[str]) -> str:
    labels = [_label(m) for m in methods]
    return labels[0] if len(labels) == 1 else f"{', '.join(labels[:-1])} and {labels[-1]}"


def _text_table(header: Sequence[str], rows: Sequence[Sequence[str]], indent: str = "") -> str:
    widths = [max(len(str(r[j])) for r in [header, *rows]) for j in range(len(header))]
    return "\n".join(
        indent + "  ".join(str(v).ljust(w) for v, w in zip(r, widths, strict=True)).rstrip()
        for r in (header, *rows)
    )
