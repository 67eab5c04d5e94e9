"""The end-of-run summary for the terminal (`collage run`, `collage report`): plain-text
tables and lines."""

from __future__ import annotations

from collage.experiment.report.decision import (
    _RANK_HEADER,
    decision_caption,
    decision_lines,
    ranking_rows,
)
from collage.experiment.report.format import (
    _fmt_num,
    _fmt_weight,
    _label,
    _odd_n,
    _text_table,
    fmt_cell,
    n_text,
    sample_size,
    statistics_of,
)
from collage.experiment.report.offline import _OFFLINE_TITLES, offline_blocks
from collage.experiment.report.retrieved import dataset_rows, embodiment_warnings
from collage.experiment.report.success import success_table
from collage.experiment.report.weights import _score_unit, read_weights
from collage.experiment.results import (
    RunResults,
)
from collage.experiment.stats import (
    AVERAGE,
)


def format_table_text(results: RunResults) -> str:
    """The success table as plain text, for the terminal: n, mean ± std and intervals."""
    stats = statistics_of(results)
    table = success_table(results, stats)
    if not table.rows:
        return "(no evaluations)"
    header = ["Method", *table.columns]
    rows = [
        [
            label,
            *(
                fmt_cell(cell) + (_odd_n(results, stats, cell) if cell is not None else "")
                for cell in table.cells[i]
            ),
        ]
        for i, label in enumerate(table.labels)
    ]
    for c in range(len(table.columns)):
        for i in table.best[c]:
            rows[i][c + 1] += " *"
    widths = [max(len(str(r[j])) for r in [header, *rows]) for j in range(len(header))]
    lines = ["  ".join(str(v).ljust(w) for v, w in zip(header, widths, strict=True))]
    lines += ["  ".join(str(v).ljust(w) for v, w in zip(r, widths, strict=True)) for r in rows]
    pct = f"{100 * stats.confidence:.0f}%"
    return "\n".join(lines) + (
        f"\n(n = {n_text(results, stats)} per cell; success rate %, mean ± std over seeds "
        f"(population) [{pct} Wilson interval over the pooled rollouts]; * = best in column)"
    )


def format_curve_text(results: RunResults) -> str:
    """The average over tasks against training steps (`[eval].at_steps`), for the
    terminal; "" for a run without snapshots."""
    stats = statistics_of(results)
    if not stats.curve_steps:
        return ""
    header = ["Method", *(f"step {s:,}" for s in stats.curve_steps)]
    rows = [
        [_label(m), *(fmt_cell(stats.curve_cell(m, AVERAGE, s)) for s in stats.curve_steps)]
        for m in results.methods
        if any(stats.curve_cell(m, AVERAGE, s) for s in stats.curve_steps)
    ]
    return _text_table(header, rows)


def format_reading_text(results: RunResults) -> list[str]:
    """What the final table supports, one line per method against BC on the average:
    the paired difference, its interval (seeds+episodes where there are several seeds,
    else the rollouts'), whether it separates the two, and a method below BC said so."""
    stats = statistics_of(results)
    if "bc" not in results.methods:
        return []
    seeds, per = sample_size(results, stats)
    several = len(seeds) > 1
    pct = f"{100 * stats.confidence:.0f}%"
    kind = (
        "training seeds and rollouts"
        if several
        else f"rollouts only: one training seed, {per or 'varying'} rollouts per cell"
    )
    lines = [f"Against BC on the average (percentage points, paired, {pct} interval over {kind}):"]
    for m in results.methods:
        d = stats.difference(m, AVERAGE, reference="bc")
        if m == "bc" or d is None or d.mean is None:
            continue
        lo, hi, sep = d.deciding(several)
        if lo is None or hi is None:
            continue
        where = "above" if d.mean > 0 else "below" if d.mean < 0 else "level with"
        verdict = (
            f"{where} BC, separated"
            if sep
            else f"{where} BC, not separated from it (the interval holds 0)"
        )
        lines.append(f"  {_label(m):<10} {d.mean:+.1f} [{lo:+.1f}, {hi:+.1f}]  {verdict}")
    return lines if len(lines) > 1 else []


def format_offline_text(results: RunResults) -> str:
    """The held-out log-likelihood table (and its differences to BC), for the terminal."""
    stats = statistics_of(results)
    blocks = [
        b for b in offline_blocks(results, stats) if b[0] == _OFFLINE_TITLES["log_likelihood"]
    ]
    if not blocks:
        return ""
    title, columns, rows, drows = blocks[0]
    text = f"{title[0].upper()}{title[1:]} — mean [interval over seeds, then folds]:\n"
    text += _text_table(["Method", *columns], rows)
    if drows:
        text += "\n" + _text_table(["Difference", *columns], drows)
    return text


def format_decision_text(results: RunResults) -> list[str]:
    """Which method to deploy and the ranking behind it, for the terminal."""
    stats = statistics_of(results)
    if not stats.rankings:
        return []
    return [
        "Which method to deploy. " + decision_caption(stats),
        *(f"  {line}" for line in decision_lines(results, stats)),
        _text_table(_RANK_HEADER, ranking_rows(stats), indent="  "),
    ]


def format_weights_text(results: RunResults) -> list[str]:
    """One line per weighted method × task: the weights with their scores, and the
    warnings of one-hot or uniform weights."""
    out = []
    for w in results.weights:
        r = read_weights(w)
        sets = ", ".join(
            f"{m} {_fmt_weight(float(x))}"
            + (f" (S {_fmt_num(float(w.scores[m]))})" if m in w.scores else "")
            for m, x in w.weights.items()
        )
        extra = (
            f"; T = {w.temperature:g}, spread/T = {_fmt_num(r.spread)}"
            if r.spread is not None
            else ""
        )
        out.append(f"  {w.task} / {_label(w.method)}: {sets}{extra}")
        if r.warning:
            out.append(f"    warning: {r.warning}")
    if out:
        unit = _score_unit(results.weights[0])
        out.insert(0, f"Modality weights w = softmax(S / T), S: the reference policy's {unit}:")
    return out


def format_sources_text(results: RunResults) -> list[str]:
    """The retrieved sets' datasets, where a prior has several or an embodiment differs."""
    rows = dataset_rows(results)
    several = any(len(c.by_dataset) > 1 for c in results.compositions)
    out = [f"  {r[0]} / {r[1]}: {r[3]}" for r in rows] if several else []
    out += [f"  warning: {w}" for w in embodiment_warnings(results)]
    return ["Retrieved data by dataset:", *out] if out else []
