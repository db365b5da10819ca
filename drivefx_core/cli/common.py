"""What every command shares: parsing numbers as one-line errors, the console, notices."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import click

from drivefx_core.errors import ConfigError
from drivefx_core.numbers import not_positive_int

CONFIG_HELP = ("TOML or YAML config file (e.g. configs/paper.toml); repeatable: files merge in order, "
               "a later file's keys win.")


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


def config_source(paths: Sequence[str]) -> str | dict[str, Any] | None:
    """``--config`` given once, several times (merged in order, as documented) or not at all."""
    for p in paths:
        if not str(p).strip():
            raise ConfigError("--config is empty; pass a TOML or YAML file, e.g. --config configs/smoke.toml.")
    if len(paths) <= 1:
        return paths[0] if paths else None
    from drivefx_core.config import load_files

    return load_files(paths)
