"""``drivefx train``, ``drivefx compare`` and ``drivefx evaluate``.

Every input problem is a :class:`~drivefx_core.errors.DrivefxError` raised before
anything trains; the ``drivefx`` group prints it as one line (exit status 2).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any

import click

from drivefx_core.cli.common import CONFIG_HELP, config_source, console, echo_notices, positive_int
from drivefx_core.errors import ConfigError, DrivefxError
from drivefx_core.trialfolder import ERROR_FILE, EVALUATION_FILE

_SET_HELP = "Override one config key, e.g. --set ppo.learning_rate=1e-4 (repeatable; docs/configuration.md)."


def _seed(value: str | None) -> int | None:
    if value is None:
        return None
    try:
        return int(value)
    except ValueError:
        raise ConfigError(f"--seed must be an integer in [0, 999], got {value!r}.") from None


def _fmt(x: Any, nd: int = 2) -> str:
    return "n/a" if x is None else f"{x:.{nd}f}"


def _result_line(res) -> str:
    where = f"{res.label} seed {res.seed}"
    if res.state != "done":
        word = {"interrupted": "STOPPED", "damaged": "DAMAGED"}.get(res.state, "FAILED")
        see = f" (see {res.out}/{ERROR_FILE})" if os.path.isfile(os.path.join(res.out, ERROR_FILE)) \
            and res.state == "failed" else ""
        return f"  {word:<7} {where}: {res.error}{see}"
    ev = res.evaluation or {}
    tag = "skipped (done before)" if res.skipped else (
        f"resumed from step {res.resumed_from}" if res.resumed_from else "trained"
    )
    if res.note:  # re-evaluated or repaired: never call that "trained"
        tag = res.note
    line = (
        f"  done    {where}: return {_fmt(ev.get('mean_return'))}, survival "
        f"{_fmt(ev.get('mean_survival_s'), 1)} s, crash {_fmt(ev.get('crash_rate'))}, "
        f"train {_fmt(res.train_seconds, 1)} s [{tag}]"
    )
    return "\n".join([line, *(f"          could not learn? {f}" for f in _learning_flags(res.out))])


def _learning_flags(folder: str) -> list[str]:
    """What a finished trial's own logs say it could not learn (the report's learning flags,
    docs/extractors.md): said when it finishes, not only in the report."""
    from drivefx_core.report.data import read_csv_rows
    from drivefx_core.report.diagnostics import learning_flags
    from drivefx_core.trialfolder import DIAGNOSTICS_FILE, PROGRESS_FILE

    return learning_flags(read_csv_rows(Path(folder) / PROGRESS_FILE), read_csv_rows(Path(folder) / DIAGNOSTICS_FILE))


@click.command("train")
@click.argument("extractor")
@click.option("--scenario", metavar="NAME", help="Scenario name (drivefx scenarios); default: env.scenario = paper.")
@click.option("--steps", metavar="N", help="Training steps (train.steps).")
@click.option("--seed", metavar="K", help="Trial seed in [0, 999] (default 0).")
@click.option("--out", metavar="DIR", help="Trial folder (default runs/<extractor>_seed<K>).")
@click.option("--config", "config_file", metavar="FILE", multiple=True, help=CONFIG_HELP)
@click.option("--set", "sets", multiple=True, metavar="KEY=VALUE", help=_SET_HELP)
@click.option("--progress/--no-progress", default=True, help="Rich progress bar (on a terminal).")
def train_command(extractor, scenario, steps, seed, out, config_file, sets, progress):
    """Train PPO with one EXTRACTOR and evaluate it (rerun the same command to resume)."""
    from drivefx_core.study import plan_train
    from drivefx_core.trial import run_trial

    spec = plan_train(
        extractor, steps=positive_int(steps, "--steps"), seed=_seed(seed), scenario=scenario, out=out,
        config=config_source(config_file), sets=sets, command=sys.argv, progress=progress,
    )
    echo_notices(spec.notices)
    from drivefx_core.trialfolder.checks import check_trial

    damage = check_trial(spec.out)
    if damage.damaged:
        click.echo(f"Repair: {damage.describe()}; this run will {damage.plan_text()}.")
    cfg = spec.config
    state = "already done, nothing to train" if damage.done else "training"
    click.echo(
        f"Trial {spec.out}: {spec.label} seed {spec.seed}, scenario {cfg['env']['scenario']}, "
        f"{cfg['train']['steps']:,} steps ({state})."
    )
    res = run_trial(spec)
    click.echo(_result_line(res))
    if res.state != "done":
        raise DrivefxError(
            f"trial {spec.out} failed: {res.error}; details in {spec.out}/error.txt, rerun to resume."
        )
    click.echo(f"Evaluation: {spec.out}/{EVALUATION_FILE}")


@click.command("compare")
@click.argument("extractors", nargs=-1)
@click.option("--steps", metavar="N", help="Training steps per trial (train.steps).")
@click.option("--seeds", metavar="K", help="Seeds per extractor: 0..K-1 (study.seeds).")
@click.option("--scenario", metavar="NAME", help="Scenario name (env.scenario, default paper).")
@click.option("--out", metavar="DIR", help="Study folder (default studies/<scenario>_<steps>).")
@click.option("--pretrained", is_flag=True, default=None,
              help="Pretrained variants where weights exist (paper Fig. 7); sam_msnet has none.")
@click.option("--config", "config_file", metavar="FILE", multiple=True, help=CONFIG_HELP)
@click.option("--set", "sets", multiple=True, metavar="KEY=VALUE", help=_SET_HELP)
@click.option("--progress/--no-progress", default=True, help="Rich progress bar (on a terminal).")
@click.option("--executor", "executor_name", default="local", metavar="local|ray",
              help="Where trials run: local (one after another, here) or ray (one Ray task per "
                   "trial; pip install 'drivefx[ray]'; docs/scaling.md).")
@click.option("--jobs", metavar="N|auto",
              help="Local executor: trials at once, each in its own process with its share of the "
                   "cores (study.jobs, default 1; auto = cores // train.n_envs; docs/performance.md).")
@click.option("--address", metavar="ADDR",
              help="Ray cluster to join (auto, HOST:6379, ray://HOST:10001); default: a local one.")
@click.option("--cpus-per-trial", metavar="N", help="Ray: CPUs per trial (default train.n_envs).")
@click.option("--gpus-per-trial", metavar="X",
              help="Ray: GPUs per trial, fractions allowed (default: a share of the cluster's GPUs).")
@click.option("--report/--no-report", default=True, expose_value=False,
              callback=lambda ctx, _param, value: ctx.meta.__setitem__("drivefx.report", value),
              help="Write STUDY/report/ (drivefx report) at the end; a failed report only warns.")
@click.option("--robustness", is_flag=True, default=False, expose_value=False,
              callback=lambda ctx, _param, value: ctx.meta.__setitem__("drivefx.robustness", value),
              help="Then run drivefx robustness on the study (every arm x condition; docs/robustness.md).")
@click.option("--allow-blind", "allow_blind", multiple=True, metavar="NAME",
              help="Train NAME even if the signal check finds it blind or dead at initialisation "
                   "(repeatable; 'all'; docs/extractors.md, \"The signal check\").")
def compare_command(extractors, steps, seeds, scenario, out, pretrained, config_file, sets, progress,
                    executor_name, jobs, address, cpus_per_trial, gpus_per_trial, allow_blind):
    """Train and evaluate every EXTRACTOR x seed, then summarise (default: the paper's four).

    Rerunning the same command skips finished trials and resumes the others.
    """
    from drivefx_core.executors import make_executor
    from drivefx_core.study import plan_study, run_study

    executor = make_executor(executor_name, address=address, cpus_per_trial=cpus_per_trial,
                             gpus_per_trial=gpus_per_trial, progress=progress)
    if jobs is not None and str(executor_name).strip().lower() != "local":
        raise ConfigError("--jobs is for the local executor; with --executor ray, Ray runs as many "
                          "trials at once as --cpus-per-trial lets fit.")
    jobs = None if jobs is None else (0 if str(jobs).strip().lower() == "auto" else
                                      positive_int(jobs, "--jobs"))
    plan = plan_study(
        list(extractors) or None, steps=positive_int(steps, "--steps"), seeds=positive_int(seeds, "--seeds"),
        scenario=scenario, out=out, config=config_source(config_file), sets=sets, pretrained=pretrained,
        command=sys.argv, progress=progress, jobs=jobs, allow_blind=allow_blind,
    )
    if executor_name.strip().lower() == "local":  # trials run here (a Ray worker checks its own)
        from drivefx_core.config import check_device

        check_device(plan.config.ppo.device)
    echo_notices(plan.notices)
    for line in plan.repairs:
        click.echo(f"Repair: {line}")
    n, todo = len(plan.specs), len(plan.pending)
    click.echo(
        f"Study {plan.out}: {len(plan.arms)} extractor(s) x {len(plan.seeds)} seed(s) = {n} trial(s) "
        f"on {plan.config.env.scenario}, {plan.config.train.steps:,} steps each; "
        f"{n - todo} done already, {todo} to run."
    )
    summary = run_study(plan, executor, on_result=lambda r: click.echo(_result_line(r)))
    from drivefx_core.cli.tables import Column, print_table

    title, rows, notes = summary.display()
    print_table([Column(*c) for c in summary.DISPLAY_COLUMNS], rows, title=title, footnotes=notes)
    click.echo(f"Summary: {plan.out}/summary.csv, {plan.out}/summary.md")
    if click.get_current_context().meta.get("drivefx.robustness"):  # --robustness: before the report
        from drivefx_core.cli.robustness import robustness_after_compare

        robustness_after_compare(plan.out)
    fresh = _report_up_to_date(plan.out) if todo == 0 and not plan.repairs else None
    if fresh is not None and click.get_current_context().meta.get("drivefx.report", True):
        click.echo(f"Report: {fresh} (up to date: nothing ran; `drivefx report {plan.out}` rebuilds it)")
    elif click.get_current_context().meta.get("drivefx.report", True):  # --no-report skips it
        try:  # never fails the compare: report_after_compare prints a warning instead
            from drivefx_core.progress import phase_bar
            from drivefx_core.report import report_after_compare

            with phase_bar("report", enabled=progress):
                report_after_compare(plan.out)
        except Exception as exc:
            click.echo(f"Warning: no report ({type(exc).__name__}: {exc}).", err=True)
    if summary.missing:
        lines = ", ".join(f"{m['label']} seed {m['seed']} ({m['state']})" for m in summary.missing)
        raise DrivefxError(
            f"{len(summary.missing)} trial(s) not done: {lines}; see summary.md and each error.txt, "
            "then rerun the same command to retry them."
        )


def _report_up_to_date(study: Path) -> Path | None:
    """``report/index.html`` when it is newer than everything it is built from (K02: a rerun with
    nothing to do rebuilt it, GIFs included, in longer than the trials took); else None.

    "Everything" is the study's files and the report's own code: a report built by an older
    drivefx (an upgrade, an edit in an editable install) is rebuilt.
    """
    import drivefx_core.report as report_package
    from drivefx_core.report import default_report_dir

    index = default_report_dir(study) / "index.html"
    try:
        built = index.stat().st_mtime
        # the trials' files, the baselines and the robustness matrix; not study.json or the
        # summary, which every run rewrites from the same trials
        inputs = [p for p in study.glob("*/seed_*/*") if p.is_file()]
        inputs += [p for p in (study / "baselines.json", *study.glob("robustness/*.json")) if p.is_file()]
        inputs += list(Path(report_package.__file__).parent.glob("*.py"))
        newest = max((p.stat().st_mtime for p in inputs), default=float("inf"))
    except OSError:
        return None
    return index if newest <= built else None


@click.command("evaluate")
@click.argument("run")
@click.option("--episodes", metavar="N", help="Episodes (default: the trial's eval.episodes).")
@click.option("--out", metavar="FILE", help="Write the evaluation JSON here.")
@click.option("--scenario", metavar="NAME", help="Evaluate on another scenario with the same action space "
              "(docs/robustness.md).")
@click.option("--perturb", multiple=True, metavar="KIND=LEVEL",
              help="Perturb the evaluation, e.g. noise=2 (repeatable; levels 0-3; docs/robustness.md).")
def evaluate_command(run, episodes, out, scenario, perturb):
    """Evaluate the model.zip of trial folder RUN on its fixed evaluation seeds."""
    from rich.table import Table

    from drivefx_core.study import evaluate_run

    condition = ""
    if scenario or perturb:  # drivefx_core.robustness checks everything before an episode runs
        from drivefx_core.robustness import evaluate_run_under

        ev, cond = evaluate_run_under(run, scenario, perturb, positive_int(episodes, "--episodes"), out)
        condition = f", {cond.id}"
    else:
        ev = evaluate_run(run, episodes=positive_int(episodes, "--episodes"), out=out, progress=True)
    # the title on its own line: a table title wraps at the table's width, mid-phrase (H05)
    click.echo(f"{run}: {ev.n_episodes} episode{'' if ev.n_episodes == 1 else 's'} of {ev.scenario}"
               f"{condition} (deterministic)")
    table = Table()
    for h in ("seed", "steps", "survival s", "return", "end"):
        table.add_column(h, justify="right")
    for e in ev.episodes:
        table.add_row(str(e.seed), str(e.steps), f"{e.survival_s:.1f}", f"{e.episode_return:.2f}",
                      e.termination_reason)
    con = console()
    con.print(table)
    click.echo(
        f"mean return {ev.mean_return:.3f} (sd {ev.std_return:.3f}), mean survival "
        f"{ev.mean_survival_s:.2f} s, crash rate {ev.crash_rate:.2f}, off-road rate {ev.off_road_rate:.2f}"
    )
    if condition:
        click.echo(f"Condition: {condition.lstrip(', ')} (docs/robustness.md)")
    if out:
        click.echo(f"Wrote {out}")


__all__ = ["compare_command", "evaluate_command", "train_command"]
