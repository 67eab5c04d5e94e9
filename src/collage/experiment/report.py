"""`collage report RUN_DIR`: the paper's tables and figures for one run, in Markdown and HTML.

Reads only `results.json` and `previews/` (collage.experiment.results). Writes
`report/report.md` (figures as PNG files beside it) and `report/report.html` (one
self-contained file, figures embedded as base64 PNGs).

Contents: success rate per task × method, mean ± std over seeds, best in bold (Table 1);
modality weights per task (table and bar chart, the weights figure); make-up of each
retrieved set by source task (pie charts, the retrieved-data distribution figure); a
target segment's frames beside its top matches per retrieved set; run metadata.
"""

from __future__ import annotations

import base64
import html
import io
import math
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from collage.atomic import atomic_dir
from collage.experiment.methods import METHODS
from collage.experiment.results import PreviewMatch, RunResults

REPORT_DIR = "report"
OTHERS_FRACTION = 0.10  # the paper groups source tasks under 10% as "others"


@dataclass(frozen=True)
class Cell:
    mean: float  # percent
    std: float  # percent, population std over seeds (ddof=0)
    n: int  # seeds


@dataclass(frozen=True)
class SuccessTable:
    """Rows = methods, columns = tasks + "Avg."; `best[c]` = row indices in bold."""

    columns: tuple[str, ...]
    rows: tuple[str, ...]
    labels: tuple[str, ...]
    cells: tuple[tuple[Cell | None, ...], ...]
    best: tuple[frozenset[int], ...]


def _cell(values: Sequence[float]) -> Cell | None:
    if not values:
        return None
    arr = 100.0 * np.asarray(values, dtype=np.float64)
    return Cell(float(arr.mean()), float(arr.std()), len(arr))


def success_table(results: RunResults) -> SuccessTable:
    """Table 1: success rate (%) per task and method, mean ± std over seeds.

    The average column averages a seed's success over all tasks first, then takes mean
    ± std over seeds, so its std is the spread of the benchmark score, as in the paper.
    """
    per: dict[tuple[str, str], dict[int, float]] = defaultdict(dict)
    for r in results.evaluations:
        per[(r.method, r.task)][r.seed] = r.success_rate
    methods = [m for m in results.methods if any(k[0] == m for k in per)]
    tasks = list(results.tasks)
    cells: list[tuple[Cell | None, ...]] = []
    for m in methods:
        row: list[Cell | None] = [_cell(list(per[(m, t)].values())) for t in tasks]
        seeds_all = [s for s in results.seeds if all(s in per[(m, t)] for t in tasks)]
        avg = [float(np.mean([per[(m, t)][s] for t in tasks])) for s in seeds_all]
        row.append(_cell(avg) if len(tasks) > 1 else row[0] if row else None)
        cells.append(tuple(row))
    columns = (*tasks, "Avg.")
    best: list[frozenset[int]] = []
    for c in range(len(columns)):
        means = [row[c].mean for row in cells if row[c] is not None]
        if not means:
            best.append(frozenset())
            continue
        top = max(means)
        best.append(
            frozenset(
                i for i, row in enumerate(cells) if row[c] is not None and row[c].mean >= top - 1e-9
            )
        )
    labels = tuple(METHODS[m].label if m in METHODS else m for m in methods)
    return SuccessTable(columns, tuple(methods), labels, tuple(cells), tuple(best))


def _fmt_cell(cell: Cell | None, bold: bool, *, markdown: bool) -> str:
    if cell is None:
        return "–"
    text = f"{cell.mean:.1f} ± {cell.std:.1f}" if cell.n > 1 else f"{cell.mean:.1f}"
    if not bold:
        return text if markdown else html.escape(text)
    return f"**{text}**" if markdown else f"<b>{html.escape(text)}</b>"


def _md_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(out)


def _html_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    head = "".join(f"<th>{h}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _success_rows(table: SuccessTable, *, markdown: bool) -> list[list[str]]:
    rows = []
    for i, label in enumerate(table.labels):
        cells = [
            _fmt_cell(table.cells[i][c], i in table.best[c], markdown=markdown)
            for c in range(len(table.columns))
        ]
        rows.append([label if markdown else html.escape(label), *cells])
    return rows


# --- weights -----------------------------------------------------------------------------


def weights_by_task(results: RunResults) -> tuple[list[str], list[str], np.ndarray]:
    """(tasks, modalities, [tasks, modalities] weights averaged over seeds)."""
    tasks = [t for t in results.tasks if any(w.task == t for w in results.weights)]
    mods: list[str] = []
    for w in results.weights:
        mods += [m for m in w.weights if m not in mods]
    mat = np.zeros((len(tasks), len(mods)))
    for i, t in enumerate(tasks):
        rows = [w for w in results.weights if w.task == t]
        for j, m in enumerate(mods):
            mat[i, j] = float(np.mean([w.weights.get(m, 0.0) for w in rows]))
    return tasks, mods, mat


# --- figures -------------------------------------------------------------------------------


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


def weights_figure(tasks: list[str], mods: list[str], mat: np.ndarray) -> bytes:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(max(4.0, 1.2 * len(tasks) * max(1, len(mods)) / 2), 3.2))
    width = 0.8 / max(1, len(mods))
    x = np.arange(len(tasks))
    for j, m in enumerate(mods):
        ax.bar(x + (j - (len(mods) - 1) / 2) * width, mat[:, j], width, label=m)
    ax.set_xticks(x, tasks, rotation=20, ha="right")
    ax.set_ylabel("weight")
    ax.set_ylim(0, 1)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))  # off the bars
    ax.set_title("COLLAGE modality weights per target task")
    return _png(fig)


def group_small(counts: dict[str, int], fraction: float = OTHERS_FRACTION) -> dict[str, int]:
    """Source tasks under `fraction` of the total folded into "others" (as the paper)."""
    total = sum(counts.values())
    if total == 0:
        return {}
    out: dict[str, int] = {}
    others = 0
    for k, v in sorted(counts.items(), key=lambda kv: (-kv[1], kv[0])):
        if v / total < fraction:
            others += v
        else:
            out[k] = v
    if others:
        out["others"] = others
    return out


def composition_figure(results: RunResults, task: str) -> bytes | None:
    comps = [c for c in results.compositions if c.task == task and sum(c.counts.values()) > 0]
    if not comps:
        return None
    plt = _pyplot()
    n = len(comps)
    fig, axes = plt.subplots(1, n, figsize=(3.0 * n, 3.2), squeeze=False)
    grouped_all = [group_small(dict(c.counts)) for c in comps]
    # One colour per source task across all pies, so slices compare at a glance.
    names = sorted({k for g in grouped_all for k in g if k != "others"})
    cmap = plt.get_cmap("tab20")
    colors = {k: cmap(i % 20) for i, k in enumerate(names)} | {"others": (0.8, 0.8, 0.8, 1.0)}
    for ax, comp, grouped in zip(axes[0], comps, grouped_all, strict=True):
        ax.pie(
            list(grouped.values()),
            labels=list(grouped),
            colors=[colors[k] for k in grouped],
            autopct="%1.0f%%",
            textprops={"fontsize": 7},
        )
        ax.set_title(comp.retrieval, fontsize=9)
    fig.suptitle(f"retrieved data by source task: {task}", fontsize=10)
    return _png(fig)


def _strip(frames: np.ndarray) -> np.ndarray:
    return np.concatenate(list(frames), axis=1) if len(frames) else np.zeros((8, 8, 3), np.uint8)


def _match_caption(m: PreviewMatch) -> str:
    return f"{m.retrieval} #{m.rank + 1}: {m.source_task} {m.episode_key}[{m.start}:{m.end}]"


def preview_figure(run_dir: Path, rel: str) -> tuple[bytes, str] | None:
    from collage.experiment.results import Preview

    path = run_dir / rel
    if not path.is_file():
        return None
    p = Preview.load(path)
    plt = _pyplot()
    rows = [(f"target {p.episode_key}[{p.start}:{p.end}]", p.target)]
    rows += [(_match_caption(m), f) for m, f in zip(p.matches, p.frames, strict=True)]
    h, w = p.target.shape[1:3]
    n = max(1, p.target.shape[0])
    fig, axes = plt.subplots(len(rows), 1, figsize=(1.1 * n, 1.25 * len(rows) * h / w + 0.3))
    axes = np.atleast_1d(axes)
    for ax, (caption, frames) in zip(axes, rows, strict=True):
        ax.imshow(_strip(frames))
        ax.set_axis_off()
        ax.set_title(caption, fontsize=7, loc="left")
    caption = f"{p.task}: target segment {p.episode_key}[{p.start}:{p.end}] and its top matches"
    return _png(fig), caption


# --- metadata --------------------------------------------------------------------------------


def stage_rows(results: RunResults) -> list[list[str]]:
    """Per stage: computed in this run (count, wall and CPU seconds) and reused from the
    cache (count, and the seconds they took when they were computed)."""
    agg: dict[str, list[float]] = {}
    for t in results.stage_times:
        a = agg.setdefault(t.stage, [0, 0.0, 0.0, 0, 0.0])
        if t.cached:
            a[3] += 1
            a[4] += t.seconds
        else:
            a[0] += 1
            a[1] += t.seconds
            a[2] += t.cpu_seconds
    return [
        [s, str(int(a[0])), f"{a[1]:.1f}", f"{a[2]:.1f}", str(int(a[3])), f"{a[4]:.1f}"]
        for s, a in agg.items()
    ]


_STAGE_HEADER = [
    "stage",
    "computed",
    "wall s",
    "CPU s (all processes)",
    "reused",
    "wall s when computed",
]


def _fmt_weight(x: float) -> str:
    return f"{x:.2f}" if math.isfinite(x) else "–"


# --- rendering ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Figure:
    name: str
    caption: str
    png: bytes


def build_figures(results: RunResults, run_dir: Path) -> list[Figure]:
    figs: list[Figure] = []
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
        if rel:
            got = preview_figure(run_dir, rel)
            if got is not None:
                figs.append(Figure(f"matches-{i}.png", got[1], got[0]))
    return figs


def render_markdown(results: RunResults, figures: Sequence[Figure]) -> str:
    table = success_table(results)
    out = [f"# COLLAGE run `{results.name}`", ""]
    out += [f"Started {results.started}, finished {results.finished or '(unfinished)'}.", ""]
    out += ["## Success rate (%)", ""]
    if table.rows:
        out += [
            "Mean ± std over seeds "
            f"({', '.join(str(s) for s in results.seeds)}); best per column in bold.",
            "",
            _md_table(["Method", *table.columns], _success_rows(table, markdown=True)),
        ]
    else:
        out += ["No evaluations in this run."]
    tasks, mods, mat = weights_by_task(results)
    out += ["", "## Modality weights (COLLAGE)", ""]
    if tasks:
        rows = [[t, *(_fmt_weight(x) for x in mat[i])] for i, t in enumerate(tasks)]
        out += [_md_table(["Task", *(f"w_{m}" for m in mods)], rows)]
    else:
        out += ["No COLLAGE weights in this run."]
    out += ["", "## Retrieved data by source task", ""]
    comp_rows = [
        [c.task, c.retrieval, str(sum(c.counts.values())), str(c.frames), _top_sources(c.counts)]
        for c in results.compositions
    ]
    if comp_rows:
        header = ["Target", "Retrieved set", "matches", "frames", "largest sources"]
        out += [_md_table(header, comp_rows)]
    else:
        out += ["No retrieval in this run."]
    out += ["", "## Figures", ""]
    for f in figures:
        alt = f.caption.replace("[", "(").replace("]", ")")
        out += [f"![{alt}]({f.name})", "", f"*{f.caption}*", ""]
    out += ["## Run metadata", "", "### Time per stage", ""]
    out += [_md_table(_STAGE_HEADER, stage_rows(results)), ""]
    out += ["### Package versions", ""]
    out += [_md_table(["package", "version"], [[k, v] for k, v in results.versions.items()])]
    if results.notes:
        out += ["", "### Notes", "", *(f"- {n}" for n in results.notes)]
    out += ["", "### Configuration", "", "```toml", results.config_text.rstrip(), "```", ""]
    return "\n".join(out)


def _top_sources(counts: dict[str, int] | object, n: int = 3) -> str:
    items = sorted(dict(counts).items(), key=lambda kv: (-kv[1], kv[0]))  # type: ignore[call-overload]
    total = sum(v for _, v in items) or 1
    return ", ".join(f"{k} {100 * v / total:.0f}%" for k, v in items[:n])


_CSS = """
body{font-family:system-ui,sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;margin:1em 0;font-size:14px}
th,td{border:1px solid #ccc;padding:4px 8px;text-align:right}
th:first-child,td:first-child{text-align:left}
th{background:#f3f3f3} figure{margin:1.5em 0} img{max-width:100%}
figcaption{font-size:13px;color:#555} pre{background:#f7f7f7;padding:1em;overflow:auto}
"""


def render_html(results: RunResults, figures: Sequence[Figure]) -> str:
    e = html.escape
    table = success_table(results)
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'>",
        f"<title>COLLAGE run {e(results.name)}</title><style>{_CSS}</style></head><body>",
        f"<h1>COLLAGE run <code>{e(results.name)}</code></h1>",
        f"<p>Started {e(results.started)}, finished {e(results.finished or '(unfinished)')}.</p>",
        "<h2>Success rate (%)</h2>",
    ]
    if table.rows:
        seeds = ", ".join(str(s) for s in results.seeds)
        parts.append(f"<p>Mean ± std over seeds ({e(seeds)}); best per column in bold.</p>")
        header = ["Method", *(e(c) for c in table.columns)]
        parts.append(_html_table(header, _success_rows(table, markdown=False)))
    else:
        parts.append("<p>No evaluations in this run.</p>")
    tasks, mods, mat = weights_by_task(results)
    parts.append("<h2>Modality weights (COLLAGE)</h2>")
    if tasks:
        rows = [[e(t), *(_fmt_weight(x) for x in mat[i])] for i, t in enumerate(tasks)]
        parts.append(_html_table(["Task", *(f"w<sub>{e(m)}</sub>" for m in mods)], rows))
    else:
        parts.append("<p>No COLLAGE weights in this run.</p>")
    parts.append("<h2>Retrieved data by source task</h2>")
    comp_rows = [
        [
            e(c.task),
            e(c.retrieval),
            str(sum(c.counts.values())),
            str(c.frames),
            e(_top_sources(c.counts)),
        ]
        for c in results.compositions
    ]
    if comp_rows:
        header = ["Target", "Retrieved set", "matches", "frames", "largest sources"]
        parts.append(_html_table(header, comp_rows))
    parts.append("<h2>Figures</h2>")
    for f in figures:
        b64 = base64.b64encode(f.png).decode("ascii")
        parts.append(
            f"<figure><img alt='{e(f.caption)}' src='data:image/png;base64,{b64}'>"
            f"<figcaption>{e(f.caption)}</figcaption></figure>"
        )
    parts.append("<h2>Run metadata</h2><h3>Time per stage</h3>")
    parts.append(_html_table(_STAGE_HEADER, [[e(c) for c in r] for r in stage_rows(results)]))
    parts.append("<h3>Package versions</h3>")
    parts.append(
        _html_table(["package", "version"], [[e(k), e(v)] for k, v in results.versions.items()])
    )
    if results.notes:
        parts.append("<h3>Notes</h3><ul>" + "".join(f"<li>{e(n)}</li>" for n in results.notes))
        parts.append("</ul>")
    parts.append(f"<h3>Configuration</h3><pre>{e(results.config_text)}</pre>")
    parts.append("</body></html>")
    return "\n".join(parts)


def write_report(run_dir: str | Path) -> tuple[Path, Path]:
    """Render `run_dir/report/report.md` and `report.html`; returns both paths."""
    run_dir = Path(run_dir)
    results = RunResults.load(run_dir)
    figures = build_figures(results, run_dir)
    dst = run_dir / REPORT_DIR
    with atomic_dir(dst, overwrite=True) as tmp:
        for f in figures:
            (tmp / f.name).write_bytes(f.png)
        (tmp / "report.md").write_text(render_markdown(results, figures), encoding="utf-8")
        (tmp / "report.html").write_text(render_html(results, figures), encoding="utf-8")
    return dst / "report.md", dst / "report.html"


def format_table_text(results: RunResults) -> str:
    """The success table as plain text, for the terminal."""
    table = success_table(results)
    if not table.rows:
        return "(no evaluations)"
    header = ["Method", *table.columns]
    rows = [
        [
            label,
            *(_fmt_cell(table.cells[i][c], False, markdown=True) for c in range(len(header) - 1)),
        ]
        for i, label in enumerate(table.labels)
    ]
    for c in range(len(table.columns)):
        for i in table.best[c]:
            rows[i][c + 1] += " *"
    widths = [max(len(str(r[j])) for r in [header, *rows]) for j in range(len(header))]
    lines = ["  ".join(str(v).ljust(w) for v, w in zip(header, widths, strict=True))]
    lines += ["  ".join(str(v).ljust(w) for v, w in zip(r, widths, strict=True)) for r in rows]
    return "\n".join(lines) + "\n(* = best in column; success rate %, mean ± std over seeds)"
