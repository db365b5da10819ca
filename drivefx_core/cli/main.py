"""``drivefx``: the command group.

Expected errors (:class:`~drivefx_core.errors.DrivefxError`) are printed as one
line and exit with status 2; a traceback means a bug. Ctrl-C, SIGTERM and SIGHUP
stop a run cleanly (trials marked ``interrupted``) and exit with 128 + the signal
number (130, 143, 129).

Each subcommand's module is imported only when that subcommand runs (or its
``--help`` is asked for): several load torch and SB3 (1.5-3 s), which
``drivefx --help``, ``--version`` and a typo do not need.
"""

from __future__ import annotations

import errno
import importlib
import signal
import sys
from collections.abc import Callable

import click

from drivefx_core.errors import (
    DrivefxError,
    did_you_mean,
    disk_full_cause,
    disk_full_message,
    file_in_the_way,
)
from drivefx_core.interrupt import Interrupted, received, signal_name, stop_on_signals
from drivefx_core.version import __version__

#: name -> (loader of the command, one-line help for ``drivefx --help``), in the order listed.
#: The help repeats each command's own first docstring line (a test keeps them equal), so
#: listing the commands imports none of them.
COMMANDS: dict[str, tuple[Callable[[], click.Command], str]] = {
    "list-extractors": (lambda: importlib.import_module("drivefx_core.cli.extractors").list_extractors_command,
                        "List registered extractors whose name matches PATTERN (fnmatch, e.g. 'sam*')."),
    "describe": (lambda: importlib.import_module("drivefx_core.cli.extractors").describe_command,
                 "Show NAME's adapter pipeline, layers, parameters and FLOPs."),
    "plugins": (lambda: importlib.import_module("drivefx_core.cli.extractors").plugins_command,
                "List plugin distributions, their versions and hooks, and broken ones with their error."),
    "scenarios": (lambda: importlib.import_module("drivefx_core.cli.scenarios").scenarios_command,
                  "List the driving scenarios (the default, paper, first)."),
    "train": (lambda: importlib.import_module("drivefx_core.cli.study").train_command,
              "Train PPO with one EXTRACTOR and evaluate it (rerun the same command to resume)."),
    "compare": (lambda: importlib.import_module("drivefx_core.cli.study").compare_command,
                "Train and evaluate every EXTRACTOR x seed, then summarise (default: the paper's four)."),
    "evaluate": (lambda: importlib.import_module("drivefx_core.cli.study").evaluate_command,
                 "Evaluate the model.zip of trial folder RUN on its fixed evaluation seeds."),
    "report": (lambda: importlib.import_module("drivefx_core.cli.report").report_command,
               "Write the report of the study folder STUDY (the --out of a drivefx compare)."),
    "export": (lambda: importlib.import_module("drivefx_core.cli.report").export_command,
               "Copy the small files of study folder STUDY into DEST (e.g. results/NAME), to commit them."),
    "bench": (lambda: importlib.import_module("drivefx_core.cli.bench").bench_command,
              "Measure NAMES (extractors or fnmatch patterns; default: the paper's four and nature_cnn)."),
    "check": (lambda: importlib.import_module("drivefx_core.cli.check").check_command,
              "Run the extractor contract on NAMES (names or fnmatch patterns, e.g. 'sam*'; default all)."),
    "robustness": (lambda: importlib.import_module("drivefx_core.cli.robustness").robustness_command,
                   "Evaluate every finished trial of STUDY on other scenarios and perturbed observations."),
    "status": (lambda: importlib.import_module("drivefx_core.cli.status").status_command,
               "Show which trials of STUDY are done, running, interrupted or still to run."),
}

#: what a stop signal leaves behind, per subcommand (the default: compare's and train's)
STOP_MESSAGES: dict[str, str] = {
    "robustness": "finished cells are kept; rerun the same command to resume.",
    "evaluate": "nothing was written (the episodes run so far are lost); rerun with fewer --episodes "
                "for a quicker answer.",
    "report": "the previous report, if any, is left as it was; rerun with fewer --reps or --no-media "
              "for a quicker one.",
    "export": "rerun the same command: export completes a partial copy.",
    "bench": "the measurements taken so far are printed above; rerun with --quick or a smaller "
             "--max-envs for a quicker benchmark.",
    "check": "no contract results were written; rerun with fewer NAMES.",
}
DEFAULT_STOP_MESSAGE = "finished trials are kept; rerun the same command to resume."


class DrivefxGroup(click.Group):
    """A click group that turns expected errors into one-line messages and imports lazily."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return [*COMMANDS, *(n for n in super().list_commands(ctx) if n not in COMMANDS)]

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        if cmd_name in COMMANDS and cmd_name not in self.commands:
            self.add_command(COMMANDS[cmd_name][0](), cmd_name)
        return super().get_command(ctx, cmd_name)

    def resolve_command(self, ctx: click.Context, args: list[str]):
        name = click.utils.make_str(args[0])
        if self.get_command(ctx, name) is None and not ctx.resilient_parsing and not name.startswith("-"):
            ctx.fail(f"No such command {name!r}.{did_you_mean(name, self.list_commands(ctx))}")
        return super().resolve_command(ctx, args)

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        """The command list from :data:`COMMANDS`: ``drivefx --help`` imports no subcommand."""
        rows = [(name, COMMANDS[name][1]) for name in COMMANDS]
        rows += [(n, c.get_short_help_str(formatter.width - 6 - max(len(n) for n in self.commands)))
                 for n, c in sorted(self.commands.items()) if n not in COMMANDS]
        with formatter.section("Commands"):
            formatter.write_dl(rows)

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
                if (line := file_in_the_way(exc) or _name_too_long(exc)) is None:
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
            kept = STOP_MESSAGES.get(ctx.invoked_subcommand or "", DEFAULT_STOP_MESSAGE)
            click.echo(f"{by}: {kept}", err=True)
            # the shell's convention: 128 + signal number (130 for Ctrl-C, 143 for SIGTERM)
            sys.exit(128 + (signum or signal.SIGINT))


def _name_too_long(exc: OSError) -> str | None:
    """One line for a path with a name over the file system's limit (255 bytes), or ``None``.

    Every subcommand's path checks (``exists``, ``is_dir``, ``stat``) can raise it; this one
    place turns it into the usual one-line error instead of a traceback.
    """
    if exc.errno != errno.ENAMETOOLONG:
        return None
    path = str(exc.filename or "")
    longest = max(path.split("/"), key=lambda part: len(part.encode()), default="")
    shown = f"{path[:60]}..." if len(path) > 60 else path
    return (f"path {shown!r} is not valid: a part of it is {len(longest.encode())} bytes long, over the "
            "file system's limit of 255 bytes per name; pass a shorter path.")


@click.group(cls=DrivefxGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="drivefx")
def cli() -> None:
    """Compare CNN feature extractors for PPO driving agents on highway-env."""


if __name__ == "__main__":
    cli()
