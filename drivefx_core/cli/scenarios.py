"""``drivefx scenarios``: list the driving scenarios."""

from __future__ import annotations

import json

import click


@click.command("scenarios")
@click.option("--json", "as_json", is_flag=True, help="Print the scenarios as a JSON list.")
def scenarios_command(as_json: bool) -> None:
    """List the driving scenarios (the default, paper, first)."""
    from drivefx_core.scenarios import list_scenarios

    scenarios = list_scenarios()
    if as_json:
        click.echo(json.dumps([s.to_dict() for s in scenarios], indent=2))
        return

    from rich.console import Console
    from rich.table import Table

    table = Table(title="drivefx scenarios (150x150 grey image observation)")
    table.add_column("name", no_wrap=True, style="bold")
    table.add_column("env id", no_wrap=True)
    table.add_column("base env", no_wrap=True)
    table.add_column("action space")
    table.add_column("policy freq", justify="right")
    table.add_column("time limit", justify="right")
    table.add_column("summary")
    for s in scenarios:
        table.add_row(
            s.name,
            s.env_id,
            s.base_env,
            s.action_space,
            f"{s.policy_frequency} Hz",
            f"{s.max_episode_steps} steps ({s.duration_s:g} s)",
            s.summary,
        )
    Console().print(table)
