"""The report's one table model: every section builds its tables once, as `Table`s, and
the two renderers (`markdown`, `html`) draw them; neither a section nor a renderer knows
the other's format.

A cell is plain text with its marks: `bold` (best in a column, an interval that excludes
0) and `sub` (a subscript after the text: w_visual). The renderers escape the text
(HTML) and draw the marks (`**…**`, `<b>…</b>`, `_sub`, `<sub>…</sub>`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass


@dataclass(frozen=True)
class Cell:
    text: str
    bold: bool = False
    sub: str = ""


@dataclass(frozen=True)
class Table:
    """A titled table: its caption above, its notes (a bulleted list) below."""

    columns: tuple[Cell, ...]
    rows: tuple[tuple[Cell, ...], ...]
    title: str = ""
    caption: str = ""
    notes: tuple[str, ...] = ()

    def __bool__(self) -> bool:  # a table without rows is not shown
        return bool(self.rows)


def cells(texts: Sequence[str | Cell]) -> tuple[Cell, ...]:
    return tuple(t if isinstance(t, Cell) else Cell(t) for t in texts)


def table(
    columns: Sequence[str | Cell],
    rows: Sequence[Sequence[str | Cell]],
    *,
    title: str = "",
    caption: str = "",
    notes: Sequence[str] = (),
) -> Table:
    """A Table from plain strings (or Cells where a cell carries marks)."""
    return Table(cells(columns), tuple(cells(r) for r in rows), title, caption, tuple(notes))
