"""The benchmarks' ``--markdown PATH``: the rich tables they print, and their notes, written as
Markdown (what ``taskgraph reproduce`` publishes; ``docs/reproduce.md``)."""

from __future__ import annotations

from pathlib import Path

from rich.table import Table
from rich.text import Text


def _cell(value: object) -> str:
    text = value.plain if isinstance(value, Text) else str(value)
    return " ".join(text.split()).replace("|", "\\|")


def table_markdown(table: Table) -> str:
    """One rich table as a Markdown table, its title a bold line above it (sections dropped)."""
    cells = [list(c.cells) for c in table.columns]
    lines = [f"**{_cell(table.title)}**", ""] if table.title else []
    lines.append("| " + " | ".join(_cell(c.header) for c in table.columns) + " |")
    lines.append("|" + "|".join("---:" if c.justify == "right" else "---" for c in table.columns)
                 + "|")  # fmt: skip
    for i in range(table.row_count):
        lines.append("| " + " | ".join(_cell(col[i]) for col in cells) + " |")
    return "\n".join(lines) + "\n"


def write_markdown(path: Path, parts: list[Table | str]) -> None:
    """Tables and lines of text, in order, into ``path`` (a blank line between them)."""
    text = "\n".join(table_markdown(p) if isinstance(p, Table) else _cell(p) + "\n" for p in parts)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="utf-8")
