"""The report's figures as PNG bytes: learning curves, the weights bar chart, the
retrieved-data pies and a target segment's frames beside its top matches."""

from __future__ import annotations

import io
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from collage.experiment.report.format import _label, statistics_of
from collage.experiment.report.retrieved import group_small
from collage.experiment.report.weights import weights_by_task
from collage.experiment.results import (
    PreviewMatch,
    RunResults,
)
from collage.experiment.stats import (
    AVERAGE,
    Statistics,
)

CURVES_PNG = "curves.png"


def curves_axes(results: RunResults, stats: Statistics) -> Any:  # a matplotlib Figure | None
    """Success against training steps, one panel per task and the average, a line per
    method with its Wilson band."""
    columns = [t for t in (*results.tasks, AVERAGE) if any(c.task == t for c in stats.curve)]
    if not columns or not stats.curve_steps:
        return None
    plt = _pyplot()
    ncols = min(3, len(columns))
    nrows = math.ceil(len(columns) / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.2 * ncols, 3.0 * nrows), squeeze=False)
    for ax in axes.flat[len(columns) :]:
        ax.set_axis_off()
    for ax, task in zip(axes.flat, columns, strict=False):
        for m in results.methods:
            pts = [c for c in (stats.curve_cell(m, task, s) for s in stats.curve_steps) if c]
            if not pts:
                continue
            x = [c.step for c in pts]
            (line,) = ax.plot(x, [c.mean for c in pts], marker="o", ms=3, label=_label(m))
            ax.fill_between(
                x,
                [c.lo for c in pts],
                [c.hi for c in pts],
                color=line.get_color(),
                alpha=0.12,
                linewidth=0,
            )
        ax.set_title(task, fontsize=9)
        ax.set_xlabel("training step", fontsize=8)
        ax.set_ylabel("success (%)", fontsize=8)
        ax.set_ylim(0, 100)
        ax.tick_params(labelsize=7)
    handles, labels = axes.flat[0].get_legend_handles_labels()
    fig.legend(
        handles,
        labels,
        loc="upper center",
        bbox_to_anchor=(0.5, 0.0),
        fontsize=8,
        ncol=min(len(labels), 6),
        frameon=False,
    )
    fig.suptitle(
        "success against training steps (checkpoints of one training; band: Wilson "
        f"{100 * stats.confidence:.0f}%)",
        fontsize=10,
    )
    fig.tight_layout()
    return fig


def _png(fig: object) -> bytes:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")  # type: ignore[attr-defined]
    plt.close(fig)  # type: ignore[arg-type]
    return buf.getvalue()


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def weights_axes(tasks: list[str], mods: list[str], mat: np.ndarray) -> Any:
    """The weights bar chart (a matplotlib Figure); wide enough that the slanted task
    names (10 pt, 20°) do not run into each other."""
    plt = _pyplot()
    per_task = max(1.2 * max(1, len(mods)) / 2, 0.11 * max(len(t) for t in tasks))
    fig, ax = plt.subplots(figsize=(max(4.0, per_task * len(tasks)), 3.2))
    width = 0.8 / max(1, len(mods))
    x = np.arange(len(tasks))
    for j, m in enumerate(mods):
        ax.bar(x + (j - (len(mods) - 1) / 2) * width, mat[:, j], width, label=m)
    ax.set_xticks(x, tasks, rotation=20, ha="right")
    ax.set_ylabel("weight")
    ax.set_ylim(0, 1)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))  # off the bars
    ax.set_title("COLLAGE modality weights per target task")
    return fig


def weights_figure(tasks: list[str], mods: list[str], mat: np.ndarray) -> bytes:
    return _png(weights_axes(tasks, mods, mat))


def _legend_columns(names: Sequence[str], width_in: float, fontsize: float) -> int:
    """Legend columns that fit `width_in` inches: a column is the longest name + swatch."""
    char_in = 0.62 * fontsize / 72  # a generous average glyph width of the sans font
    col_in = max(len(n) for n in names) * char_in + 0.55
    return max(1, min(len(names), int(width_in // col_in)))


def composition_axes(results: RunResults, task: str) -> Any:  # a matplotlib Figure | None
    """The pies of `task`'s retrieved sets: no text on or beside the slices but their
    percentages; the source tasks are named once, in a legend below all pies (one colour
    per source task across pies), so long task names never run into a neighbour."""
    comps = [c for c in results.compositions if c.task == task and sum(c.counts.values()) > 0]
    if not comps:
        return None
    plt = _pyplot()
    n = len(comps)
    grouped_all = [group_small(dict(c.counts)) for c in comps]
    names = sorted({k for g in grouped_all for k in g if k != "others"})
    legend_names = [*names, *(["others"] if any("others" in g for g in grouped_all) else [])]
    width = max(2.6 * n, 4.0)
    pie_in = min(width / n, 3.2) * 0.8  # each pie's axes: square, with a gap either side
    fig, axes = plt.subplots(1, n, figsize=(width, pie_in + 0.9), squeeze=False)
    fig.subplots_adjust(left=0.02, right=0.98, bottom=0.02, top=pie_in / (pie_in + 0.9))
    cmap = plt.get_cmap("tab20")
    colors = {k: cmap(i % 20) for i, k in enumerate(names)} | {"others": (0.8, 0.8, 0.8, 1.0)}
    for ax, comp, grouped in zip(axes[0], comps, grouped_all, strict=True):
        ax.pie(
            list(grouped.values()),
            colors=[colors[k] for k in grouped],
            autopct=lambda p: f"{p:.0f}%" if p >= 5 else "",  # tiny "others": no text
            pctdistance=0.68,
            startangle=90,
            counterclock=False,
            wedgeprops={"linewidth": 0.8, "edgecolor": "white"},
            textprops={"fontsize": 7},
        )
        total = sum(comp.counts.values())
        ax.set_title(f"{comp.retrieval}\n{total} matches", fontsize=8)
    from matplotlib.patches import Patch

    handles = [Patch(facecolor=colors[k], label=k) for k in legend_names]
    fig.legend(
        handles=handles,
        loc="upper center",
        bbox_to_anchor=(0.5, 0.0),  # below the pies; savefig's tight box takes it in
        ncol=_legend_columns(legend_names, width, 8),
        fontsize=8,
        frameon=False,
        title="source task (under 10%: others)",
        title_fontsize=8,
    )
    fig.suptitle(f"retrieved data by source task: {task}", fontsize=10)
    return fig


def composition_figure(results: RunResults, task: str) -> bytes | None:
    fig = composition_axes(results, task)
    return None if fig is None else _png(fig)


def _strip(frames: np.ndarray) -> np.ndarray:
    return np.concatenate(list(frames), axis=1) if len(frames) else np.zeros((8, 8, 3), np.uint8)


def _match_caption(m: PreviewMatch) -> str:
    return f"{m.retrieval} #{m.rank + 1}: {m.source_task} {m.episode_key}[{m.start}:{m.end}]"


def preview_figures(run_dir: Path, rel: str) -> list[tuple[bytes, str]]:
    """One figure per previewed target segment: its frames, each set's top matches, and a
    line for each set with none (the preview's note: why)."""
    from collage.experiment.results import load_previews

    path = run_dir / rel
    if not path.is_file():
        return []
    plt = _pyplot()
    out = []
    for p in load_previews(path):
        rows: list[tuple[str, np.ndarray | None]] = [
            (f"target {p.episode_key}[{p.start}:{p.end}]", p.target)
        ]
        rows += [(_match_caption(m), f) for m, f in zip(p.matches, p.frames, strict=True)]
        rows += [(f"{name}: no match shown: {note}", None) for name, note in p.notes.items()]
        h, w = p.target.shape[1:3]
        n = max(1, p.target.shape[0])
        heights = [h / w if f is not None else 0.12 for _, f in rows]
        fig, axes = plt.subplots(
            len(rows),
            1,
            figsize=(max(1.1 * n, 6.0), 1.25 * sum(heights) + 0.3 * len(rows)),
            gridspec_kw={"height_ratios": [max(r, 0.12) for r in heights]},
        )
        for ax, (caption, frames) in zip(np.atleast_1d(axes), rows, strict=True):
            ax.set_axis_off()
            if frames is None:  # a note: wrapped text in place of a strip
                ax.text(0, 0.5, caption, fontsize=6, va="center", wrap=True)
                continue
            ax.imshow(_strip(frames))
            ax.set_title(caption, fontsize=7, loc="left")
        where = f"segment {p.segment} ({p.episode_key}[{p.start}:{p.end}])"
        out.append((_png(fig), f"{p.task}: target {where} and its top matches"))
    return out


@dataclass(frozen=True)
class Figure:
    name: str
    caption: str
    png: bytes


def build_figures(results: RunResults, run_dir: Path) -> list[Figure]:
    figs: list[Figure] = []
    curves = curves_axes(results, statistics_of(results))
    if curves is not None:
        figs.append(Figure(CURVES_PNG, "success against training steps", _png(curves)))
    tasks, mods, mat = weights_by_task(results)
    if tasks:
        figs.append(
            Figure("weights.png", "COLLAGE modality weights", weights_figure(tasks, mods, mat))
        )
    for i, task in enumerate(results.tasks):
        png = composition_figure(results, task)
        if png is not None:
            figs.append(Figure(f"composition-{i}.png", f"retrieved data: {task}", png))
    for i, task in enumerate(results.tasks):
        rel = results.previews.get(task)
        for j, (png, caption) in enumerate(preview_figures(run_dir, rel) if rel else []):
            figs.append(Figure(f"matches-{i}-{j}.png", caption, png))
    return figs
