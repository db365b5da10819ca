"""``drivefx status STUDY``: which trials of a study are done, running, interrupted or still to run."""

from __future__ import annotations

import json

import click

from drivefx_core.errors import ConfigError


def _steps(t) -> str:
    if t.timesteps is None or not t.target_steps:
        return ""
    return f"{t.timesteps:,} / {t.target_steps:,} ({min(1.0, t.timesteps / t.target_steps):.0%})"


def _minutes(seconds: float | None) -> str:
    return "" if seconds is None else f"{seconds / 60:,.1f}"


def _what(t) -> str:
    """What the trial's state means for the user: its result, its ETA, or how it goes on."""
    if t.state == "done":
        return "" if t.mean_survival_s is None else f"survival {t.mean_survival_s:.2f} s"
    if t.state == "running":
        return "" if t.eta_seconds is None else f"~{t.eta_seconds / 60:,.0f} min left at this sitting's pace"
    if t.state == "interrupted":
        return (f"resumes from step {t.checkpoint:,}" if t.checkpoint else "restarts from step 0 (no checkpoint)")
    if t.state == "failed":
        return (t.error or "failed").splitlines()[0]
    return t.error or ""


@click.command("status")
@click.argument("study")
@click.option("--json", "as_json", is_flag=True, help="Print the full record as JSON.")
def status_command(study, as_json):
    """Show which trials of STUDY are done, running, interrupted or still to run.

    It reads the study folder's files only (it writes nothing, holds no lock): safe beside
    the compare that runs it. Running trials show their steps and the time left at their
    sitting's pace. A trial recorded as running in a study that no drivefx process runs was
    interrupted: rerun the study's compare (its command is in STUDY/study.json) and it
    resumes from its last checkpoint.
    """
    from drivefx_core.study.progress import study_progress

    if not study.strip():
        raise ConfigError("STUDY is empty; pass a study folder (the --out of a drivefx compare).")
    prog = study_progress(study)
    if as_json:
        click.echo(json.dumps(prog.to_json(), indent=2))
        return
    from drivefx_core.cli.tables import Column, print_table

    columns = [Column("arm", keep=9), Column("seed", "right", keep=9), Column("state", keep=9),
               Column("steps", "right", keep=6), Column("train min", "right", keep=3),
               Column("attempts", "right", keep=2), Column("", keep=7, wrap=True)]
    rows = [[t.label, str(t.seed), t.state, _steps(t), _minutes(t.train_seconds),
             "" if t.attempts is None else str(t.attempts), _what(t)] for t in prog.trials]
    counts = ", ".join(f"{n} {s}" for s in ("done", "running", "interrupted", "failed", "to run", "damaged")
                       if (n := prog.count(s)))
    who = (f"being run by drivefx pid {prog.runner_pid}" if prog.runner_pid is not None
           else "not running")
    notes = []
    if (left := prog.remaining_seconds()) and any(t.state != "done" for t in prog.trials):
        notes.append(f"About {left / 3600:,.1f} h of training left, one trial after another (running trials at "
                     "their pace, the others at their arm's finished trials'); trials side by side share it.")
    if prog.runner_pid is None and any(t.state in ("interrupted", "to run") for t in prog.trials):
        notes.append(f"To go on, rerun the study's compare ({prog.command or 'drivefx compare ... --out ' + study}): "
                     "finished trials are skipped, interrupted ones resume from their last checkpoint.")
    if any(t.state == "failed" for t in prog.trials):
        notes.append("A failed trial's error is in its folder's error.txt; a rerun of compare retries it.")
    print_table(columns, rows, title=f"{study}: {len(prog.trials)} trials ({counts}); {who}", footnotes=notes)
