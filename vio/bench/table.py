"""Markdown tables, as every benchmark prints them: whole (:func:`markdown_table`) or line by line while the
rows are measured (:func:`table_header`, then :func:`table_row` per row)."""

from __future__ import annotations

from collections.abc import Iterable, Sequence

_ALIGN = {"l": "---", "r": "---:", "c": ":---:"}


def table_header(header: Sequence[str], align: str | None = None) -> str:
    """The header line and the separator. ``align``: one character per column, ``l`` (``---``), ``r``
    (``---:``) or ``c`` (``:---:``); default all ``l``."""
    sep = [_ALIGN[a] for a in (align or "l" * len(header))]
    return "| " + " | ".join(header) + " |\n|" + "|".join(sep) + "|"


def table_row(cells: Iterable[object]) -> str:
    """One row, each cell formatted with ``str``."""
    return "| " + " | ".join(str(c) for c in cells) + " |"


def markdown_table(header: Sequence[str], rows: Iterable[Iterable[object]], align: str | None = None) -> str:
    """A whole table: :func:`table_header` and a :func:`table_row` per row."""
    return "\n".join([table_header(header, align), *(table_row(r) for r in rows)])
