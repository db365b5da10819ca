"""What every command shares: parsing numbers as one-line errors, the console, notices."""

from __future__ import annotations

from collections.abc import Sequence

import click

from drivefx_core.numbers import not_positive_int


def positive_int(value: str | None, what: str) -> int | None:
    """Parse an integer option ourselves, so a bad value is a one-line error."""
    if value is None:
        return None
    try:
        number = int(str(value).replace("_", ""))
    except ValueError:
        raise not_positive_int(what, value) from None
    if number < 1:
        raise not_positive_int(what, value)
    return number


def console():
    """A rich console; 160 columns when not a terminal (a pipe, a log file)."""
    from rich.console import Console

    console = Console()
    # not a terminal (a pipe, a log file): do not squeeze the table into 80 columns
    return console if console.is_terminal else Console(width=160)


def echo_notices(notices: Sequence[str]) -> None:
    for n in notices:
        click.echo(f"Notice: {n}")
