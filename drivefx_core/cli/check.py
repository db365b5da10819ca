"""``drivefx check``: the contract kit over registered extractors, as a table or JSON."""

from __future__ import annotations

import json
import sys
import time
from contextlib import nullcontext
from typing import Any

import click
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from drivefx_core.contract_targets import ContractTarget, select_targets
from drivefx_core.testing import (
    CONTRACT_SHAPES,
    SIGNAL_CHECK,
    contract_checks,
    forward_check,
    iter_contract,
)


def check_rows(
    targets: list[ContractTarget], *, ppo: bool = True, console: Console | None = None,
    options: dict[str, Any] | None = None,
) -> list[dict[str, Any]]:
    """Run the contract on each target; one row per target with its checks' results."""
    rows = []
    for target in targets:
        row: dict[str, Any] = {
            "extractor": target.name,
            "plugin": target.plugin,
            "distribution": target.distribution,
            "version": target.version,
            "passed": False,
            "seconds": 0.0,
            "load_error": target.load_error,
            "checks": [],
        }
        if target.load_error is None:
            start = time.perf_counter()
            row["checks"] = [r.to_dict() for r in iter_contract(target.name, ppo=ppo, **(options or {}))]
            row["seconds"] = round(time.perf_counter() - start, 3)
            row["passed"] = all(c["passed"] for c in row["checks"])
        if console is not None:  # progress: a contract takes seconds per extractor
            ok = sum(c["passed"] for c in row["checks"])
            console.log(
                escape(
                    f"{target.name}: {ok}/{len(row['checks'])} checks passed in {row['seconds']:.1f}s"
                    if target.load_error is None
                    else f"{target.name}: not loaded"
                )
            )
        rows.append(row)
    return rows


def _cell(check: dict[str, Any] | None) -> str:
    if check is None:
        return "-"
    verdict = "[green]pass[/green]" if check["passed"] else "[red]FAIL[/red]"
    return f"{verdict} {check['seconds']:.2f}s"


def _header(check: str) -> str:
    # short column titles; messages and --json carry the full check names
    for shape in CONTRACT_SHAPES:
        if check == forward_check(shape):
            return "forward\n" + "x".join(map(str, shape))
    if check == SIGNAL_CHECK:
        return "signal"
    return check.replace(" + ", "\n+ ")


def _table(rows: list[dict[str, Any]], checks: list[str]) -> Table:
    table = Table(title="drivefx check")
    table.add_column("extractor", no_wrap=True)
    table.add_column("plugin", overflow="fold")
    for check in checks:
        table.add_column(_header(check), justify="right")
    table.add_column("total", justify="right")
    for r in rows:
        by_check = {c["check"]: c for c in r["checks"]}
        name = escape(r["extractor"]) if r["passed"] else f"[red]{escape(r['extractor'])}[/red]"
        if r["load_error"]:
            cells = ["[red]not loaded[/red]"] + ["-"] * (len(checks) - 1)
        else:
            cells = [_cell(by_check.get(c)) for c in checks]
        table.add_row(name, r["plugin"], *cells, f"{r['seconds']:.1f}s")
    return table


def _options(sets: tuple[str, ...]) -> dict[str, Any]:
    from drivefx_core.config import parse_value
    from drivefx_core.errors import ConfigError

    out: dict[str, Any] = {}
    for item in sets:
        key, eq, value = item.partition("=")
        if not eq or not key.strip():
            raise ConfigError(f"--set {item!r} is not OPTION=VALUE; e.g. --set norm=freeze.")
        out[key.strip()] = parse_value(value)
    return out


@click.command("check")
@click.argument("names", nargs=-1)
@click.option("--no-ppo", is_flag=True, help="Skip the PPO learn + save/load check (quicker).")
@click.option(
    "--json", "as_json", is_flag=True, help="Print a JSON list of results instead of a table."
)
@click.option("--set", "sets", multiple=True, metavar="OPTION=VALUE",
              help="An extractor option for every check, e.g. --set norm=freeze (repeatable).")
def check_command(names: tuple[str, ...], no_ppo: bool, as_json: bool, sets: tuple[str, ...]) -> None:
    """Run the extractor contract on NAMES (names or fnmatch patterns, e.g. 'sam*'; default all).

    Exits with status 1 when any check fails; broken plugins count as failures.
    Authors can run the same checks as tests: `pytest --drivefx-contract`.
    """
    options = _options(sets)
    targets = select_targets(list(names) or ["*"])  # unknown names: one-line error, exit 2
    err = Console(stderr=True, log_path=False)
    with nullcontext() if as_json else err.status("running the contract..."):
        rows = check_rows(targets, ppo=not no_ppo, console=None if as_json else err, options=options)
    failed = [r for r in rows if not r["passed"]]
    if as_json:
        click.echo(json.dumps(rows, indent=2))
    else:
        out = Console()
        out.print(_table(rows, contract_checks(ppo=not no_ppo)))
        for r in failed:
            messages = (
                [r["load_error"]]
                if r["load_error"]
                else [c["message"] for c in r["checks"] if not c["passed"]]
            )
            for m in messages:
                out.print(f"[red]FAIL[/red] {escape(m)}", highlight=False, soft_wrap=True)
        out.print(f"{len(rows) - len(failed)} passed, {len(failed)} failed", highlight=False)
    if failed:
        sys.exit(1)
