"""One table style for every subcommand: rich in a terminal, plain lines in a pipe.

In a terminal the table fits the width: columns are dropped, least important first,
until every cell fits on its line or (for free text) wraps between words; no cell is
broken inside a word or cut off. In a pipe or a file each row is one line of columns
separated by two spaces, with no box and no colour, so ``grep`` and ``cut`` work
(``--json`` gives the full records where a command has it).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import click


@dataclass(frozen=True)
class Column:
    """A table column.

    :param header: its heading.
    :param justify: ``left`` or ``right``.
    :param keep: importance; on a narrow terminal the lowest go first (ties: rightmost first).
    :param wrap: free text that may wrap between words (its width: at least its longest word).
    """

    header: str
    justify: str = "left"
    keep: int = 0
    wrap: bool = False


def _width(col: Column, cells: Sequence[str]) -> int:
    """The narrowest this column can be without breaking a word or cutting a cell."""
    words = [w for c in cells for w in (c.split() if col.wrap else [c])]
    longest = max([len(col.header), *(len(w) for w in words)])
    if col.wrap:  # free text: a column a few words wide, never narrower than its longest word
        longest = max(longest, min(24, max([0, *(len(c) for c in cells)])))
    return longest


def fit_columns(columns: Sequence[Column], rows: Sequence[Sequence[str]], width: int) -> list[int]:
    """Indexes of the columns shown in ``width`` characters (rich's box: 3 per column + 1)."""
    shown = list(range(len(columns)))
    need = {i: _width(columns[i], [r[i] for r in rows]) for i in shown}
    while len(shown) > 1 and sum(need[i] + 3 for i in shown) + 1 > width:
        drop = min(reversed(shown), key=lambda i: columns[i].keep)
        shown.remove(drop)
    return shown


def print_table(columns: Sequence[Column], rows: Sequence[Sequence[str]], *, title: str = "",
                footnotes: Sequence[str] = (), styles: Sequence[str | None] | None = None,
                console=None) -> None:
    """Print ``rows`` under ``columns``: a fitted rich table on a terminal, plain lines elsewhere."""
    from rich.console import Console

    con = console or Console()
    rows = [[str(c) for c in r] for r in rows]
    if not con.is_terminal:
        _print_plain(columns, rows, title, footnotes)
        return
    from rich.markup import escape
    from rich.table import Table

    shown = fit_columns(columns, rows, con.width)
    hidden = [columns[i].header for i in range(len(columns)) if i not in shown]
    if title:
        con.print(f"[bold]{escape(title)}[/bold]")
    table = Table()
    for i in shown:
        col = columns[i]
        table.add_column(escape(col.header), justify=col.justify, no_wrap=not col.wrap,
                         min_width=_width(col, [r[i] for r in rows]), overflow="fold")
    for k, r in enumerate(rows):
        table.add_row(*(escape(r[i]) for i in shown), style=(styles[k] if styles else None))
    con.print(table)
    notes = list(footnotes)
    if hidden:
        notes.append(f"Not shown at {con.width} columns: {', '.join(hidden)} (widen the terminal, "
                     "or pipe the output: `| cat`).")
    for note in notes:
        con.print(escape(note), highlight=False)


def _print_plain(columns: Sequence[Column], rows: Sequence[Sequence[str]], title: str,
                 footnotes: Sequence[str]) -> None:
    """Rows as lines: columns padded to their widest cell, two spaces apart, nothing wrapped."""
    cells = [[c.header for c in columns], *[[" ".join(x.split()) for x in r] for r in rows]]
    widths = [max(len(r[i]) for r in cells) for i in range(len(columns))]
    if title:
        click.echo(title)
    for r in cells:
        parts = [r[i].rjust(widths[i]) if columns[i].justify == "right" else r[i].ljust(widths[i])
                 for i in range(len(columns))]
        click.echo("  ".join(parts).rstrip())
    for note in footnotes:
        click.echo(note)
