"""``drivefx scenarios``: list the driving scenarios."""

from __future__ import annotations

import json

import click

from drivefx_core.scenarios import list_scenarios


@click.command("scenarios")
@click.option("--json", "as_json", is_flag=True, help="Print the scenarios as a JSON list.")
def scenarios_command(as_json: bool) -> None:
    """List the driving scenarios (the default, paper, first)."""
    scenarios = list_scenarios()
    if as_json:
        click.echo(json.dumps([s.to_dict() for s in scenarios], indent=2))
        return

    from rich.console import Console
    from rich.table import Table

    console = Console()
    if not console.is_terminal:  # piped or captured: do not squeeze the table into 80 columns
        console = Console(width=max(console.width, 180))
    table = Table(title="drivefx scenarios (observation: 150x150 grey image, uint8)")
    table.add_column("name", no_wrap=True, style="bold")
    table.add_column("env id", no_wrap=True)
    table.add_column("base env", no_wrap=True)
    table.add_column("action space", no_wrap=True)
    table.add_column("policy freq", justify="right", no_wrap=True)
    table.add_column("time limit (steps)", justify="right", no_wrap=True)
    table.add_column("summary", ratio=1, min_width=20)
    for s in scenarios:
        table.add_row(
            s.name,
            s.env_id,
            s.base_env,
            _short_space(s.action_space),
            f"{s.policy_frequency} Hz",
            f"{s.max_episode_steps} ({s.duration_s:g} s)",
            s.summary,
        )
    console.print(table)


def _short_space(space: str) -> str:
    """``Box(-1.0, 1.0, (2,), float32)`` -> ``Box(2) [-1, 1]``."""
    if space.startswith("Box(") and "(" in space[4:]:
        shape = space[space.index("(", 4) : space.index(")", 4) + 1].strip("(),")
        return f"Box({shape}) [-1, 1]"
    return space
