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

    from drivefx_core.cli.tables import Column, print_table

    columns = [Column("name", keep=9), Column("env id", keep=3), Column("base env", keep=2),
               Column("action space", keep=6), Column("policy freq", "right", keep=4),
               Column("time limit (steps)", "right", keep=5), Column("summary", keep=7, wrap=True)]
    rows = [[s.name, s.env_id, s.base_env, _short_space(s.action_space), f"{s.policy_frequency} Hz",
             f"{s.max_episode_steps} ({s.duration_s:g} s)", s.summary] for s in scenarios]
    print_table(columns, rows, title="drivefx scenarios (observation: 150x150 grey image, uint8)",
                footnotes=["Every setting of every scenario: drivefx scenarios --json."])


def _short_space(space: str) -> str:
    """``Box(-1.0, 1.0, (2,), float32)`` -> ``Box(2) [-1, 1]``."""
    if space.startswith("Box(") and "(" in space[4:]:
        shape = space[space.index("(", 4) : space.index(")", 4) + 1].strip("(),")
        return f"Box({shape}) [-1, 1]"
    return space
