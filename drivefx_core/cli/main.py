"""``drivefx``: the command group.

Expected errors (:class:`~drivefx_core.errors.DrivefxError`) are printed as one
line and exit with status 2; a traceback means a bug. Ctrl-C, SIGTERM and SIGHUP
stop a run cleanly (trials marked ``interrupted``) and exit with 128 + the signal
number (130, 143, 129).
"""

from __future__ import annotations

import signal
import sys

import click

from drivefx_core import __version__
from drivefx_core.cli.bench import bench_command
from drivefx_core.cli.check import check_command
from drivefx_core.cli.extractors import describe_command, list_extractors_command, plugins_command
from drivefx_core.cli.report import export_command, report_command
from drivefx_core.cli.robustness import robustness_command
from drivefx_core.cli.scenarios import scenarios_command
from drivefx_core.cli.study import compare_command, evaluate_command, train_command
from drivefx_core.errors import DrivefxError, disk_full_cause, disk_full_message, file_in_the_way
from drivefx_core.interrupt import Interrupted, received, signal_name, stop_on_signals


class DrivefxGroup(click.Group):
    """A click group that turns expected errors into one-line messages."""

    def invoke(self, ctx: click.Context):
        try:
            with stop_on_signals():  # SIGTERM/SIGHUP take the Ctrl-C path below
                return super().invoke(ctx)
        except DrivefxError as exc:
            click.echo(f"Error: {exc}", err=True)
            sys.exit(2)
        except OSError as exc:
            full = disk_full_cause(exc)
            if full is None:
                if (line := file_in_the_way(exc)) is None:
                    raise
                click.echo(f"Error: {line}", err=True)
                sys.exit(2)
            click.echo(f"Error: {disk_full_message(full, 'drivefx ' + (ctx.invoked_subcommand or ''))}",
                       err=True)
            sys.exit(2)
        except KeyboardInterrupt as exc:
            # libraries (Ray) may re-raise a stop signal's Interrupted as a plain KeyboardInterrupt
            signum = exc.signum if isinstance(exc, Interrupted) else received()
            by = f"Stopped by {signal_name(signum)}" if signum else "Interrupted"
            kept = "finished cells" if ctx.invoked_subcommand == "robustness" else "finished trials"
            click.echo(f"{by}: {kept} are kept; rerun the same command to resume.", err=True)
            # the shell's convention: 128 + signal number (130 for Ctrl-C, 143 for SIGTERM)
            sys.exit(128 + (signum or signal.SIGINT))


@click.group(cls=DrivefxGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="drivefx")
def cli() -> None:
    """Compare CNN feature extractors for PPO driving agents on highway-env."""


for _command in (
    list_extractors_command, describe_command, plugins_command, scenarios_command,
    train_command, compare_command, evaluate_command, report_command, export_command, bench_command,
    check_command, robustness_command,
):
    cli.add_command(_command)


if __name__ == "__main__":
    cli()
