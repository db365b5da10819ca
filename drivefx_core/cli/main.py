"""``drivefx``: the command group.

Expected errors (:class:`~drivefx_core.errors.DrivefxError`) are printed as one
line and exit with status 2; a traceback means a bug.
"""

from __future__ import annotations

import importlib
import sys

import click

from drivefx_core import __version__
from drivefx_core.errors import DrivefxError

# (module, attribute) of every sub-command; a module that is not there yet is skipped.
COMMANDS = [
    ("drivefx_core.cli.extractors", "list_extractors_command"),
    ("drivefx_core.cli.extractors", "describe_command"),
    ("drivefx_core.cli.extractors", "plugins_command"),
    ("drivefx_core.cli.scenarios", "scenarios_command"),
    ("drivefx_core.cli.study", "train_command"),
    ("drivefx_core.cli.study", "compare_command"),
    ("drivefx_core.cli.study", "evaluate_command"),
    ("drivefx_core.cli.report", "report_command"),
    ("drivefx_core.cli.bench", "bench_command"),
]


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


for _module, _attr in COMMANDS:
    try:
        _cmd = getattr(importlib.import_module(_module), _attr)
    except ModuleNotFoundError as _exc:
        if _exc.name != _module:
            raise
        continue
    cli.add_command(_cmd)


if __name__ == "__main__":
    cli()
