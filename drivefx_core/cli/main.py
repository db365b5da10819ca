"""``drivefx``: the command group.

Expected errors (:class:`~drivefx_core.errors.DrivefxError`) are printed as one
line and exit with status 2; a traceback means a bug.
"""

from __future__ import annotations

import sys

import click

from drivefx_core import __version__
from drivefx_core.cli.bench import bench_command
from drivefx_core.cli.extractors import describe_command, list_extractors_command, plugins_command
from drivefx_core.cli.report import export_command, report_command
from drivefx_core.cli.scenarios import scenarios_command
from drivefx_core.cli.study import compare_command, evaluate_command, train_command
from drivefx_core.errors import DrivefxError


class DrivefxGroup(click.Group):
    """A click group that turns expected errors into one-line messages."""

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except DrivefxError as exc:
            click.echo(f"Error: {exc}", err=True)
            sys.exit(2)
        except KeyboardInterrupt:
            click.echo("Interrupted: finished trials are kept; rerun the same command to resume.", err=True)
            sys.exit(130)


@click.group(cls=DrivefxGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="drivefx")
def cli() -> None:
    """Compare CNN feature extractors for PPO driving agents on highway-env."""


for _command in (
    list_extractors_command, describe_command, plugins_command, scenarios_command,
    train_command, compare_command, evaluate_command, report_command, export_command, bench_command,
):
    cli.add_command(_command)


if __name__ == "__main__":
    cli()
