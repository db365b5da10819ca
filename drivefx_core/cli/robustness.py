"""``drivefx robustness STUDY``: every arm x condition (other scenarios, perturbations)."""

from __future__ import annotations

import math

import click

from drivefx_core.cli.common import console, positive_int
from drivefx_core.errors import first_line


def _fmt(x, nd: int = 1) -> str:
    return "n/a" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.{nd}f}"


def _table(matrix: dict, metric: str = "survival_s"):
    from rich.table import Table

    rows = [r for r in matrix["rows"] if r["metric"] == metric]
    arms = matrix["arms"]
    t = Table(title=f"{matrix['scenario']}: IQM {metric} over seeds [95% CI] (drop vs in-distribution)")
    t.add_column("condition", no_wrap=True)
    for a in arms:
        t.add_column(a, justify="right")
    for c in matrix["conditions"]:
        cells = []
        for a in arms:
            r = next((r for r in rows if r["arm"] == a and r["condition"] == c["id"]), None)
            if r is None or r["iqm"] is None:
                cells.append("n/a")
                continue
            ci = f" [{_fmt(r['iqm_ci95_low'])}, {_fmt(r['iqm_ci95_high'])}]" if r["iqm_ci95_low"] is not None else ""
            drop = "" if c["id"] == "in_distribution" else f" ({_fmt(r['drop_iqm'])})"
            cells.append(f"{_fmt(r['iqm'])}{ci}{drop}")
        t.add_row(c["id"], *cells)
    return t


def run_and_print(study, *, episodes=None, perturb=(), scenarios=None, quick=False, jobs=1, reps=None,
                  report=True) -> dict:
    """Plan (everything checked first), fill the cells, print the matrix, rebuild the report."""
    from drivefx_core.robustness import plan_robustness, run_robustness

    plan = plan_robustness(study, episodes=episodes, perturb=perturb, scenarios=scenarios, quick=quick)
    for n in plan.notices:
        click.echo(f"Notice: {n}")
    click.echo(
        f"Robustness of {plan.study}: {len({t['label'] for t in plan.trials})} arm(s), {len(plan.trials)} "
        f"trial(s) x {len(plan.conditions)} condition(s) = {plan.n_cells} cell(s), "
        f"{plan.episodes or plan.trials[0]['trial'].config.eval.episodes} episode(s) each."
    )
    matrix = run_robustness(plan, jobs=jobs, reps=reps, log=lambda m: click.echo(f"  {m}", err=True))
    run = matrix["run"]
    per_cell = (f", {run['evaluated_seconds'] / run['evaluated_cells']:.1f} s per evaluated cell"
                if run["evaluated_cells"] else "")
    click.echo(f"Cells: {run['computed']} computed, {run['cached']} reused{per_cell}; "
               f"{run['wall_seconds']:.1f} s in all.")
    console().print(_table(matrix))
    click.echo(f"Matrix: {plan.out}/matrix.csv, {plan.out}/matrix.json")
    if report:
        from drivefx_core.report import report_after_compare

        report_after_compare(plan.study)
    return matrix


@click.command("robustness")
@click.argument("study")
@click.option("--episodes", metavar="N", help="Episodes per cell: the first N of each trial's evaluation seeds.")
@click.option("--perturb", multiple=True, metavar="KIND[=LEVEL]",
              help="Only these perturbations (all levels 1-3, or one level); repeatable.")
@click.option("--scenario", "scenarios", multiple=True, metavar="NAME",
              help="Only these other scenarios (same action space); repeatable.")
@click.option("--quick", is_flag=True, default=False, help="Level 2 of every perturbation only (13 of 33 conditions).")
@click.option("--jobs", metavar="N", help="Worker processes, one trial each (default 1).")
@click.option("--reps", metavar="N", help="Bootstrap resamples per confidence interval (default 2000).")
@click.option("--report/--no-report", default=True, help="Rebuild STUDY/report/ (with its Robustness section).")
def robustness_command(study, episodes, perturb, scenarios, quick, jobs, reps, report):
    """Evaluate every finished trial of STUDY on other scenarios and perturbed observations.

    The matrix arms x conditions (in-distribution, each scenario with the same action
    space, each perturbation at levels 1-3), IQM over seeds with 95% stratified-bootstrap
    CIs and the drop from in-distribution, in STUDY/robustness/. Resumable: finished
    cells are reused. With --perturb or --scenario, only the conditions named.
    """
    run_and_print(study, episodes=positive_int(episodes, "--episodes"), perturb=perturb,
                  scenarios=list(scenarios) or None, quick=quick, jobs=positive_int(jobs, "--jobs") or 1,
                  reps=positive_int(reps, "--reps"), report=report)


def robustness_after_compare(study) -> dict | None:
    """``compare --robustness``: never fails the compare (a warning line instead)."""
    try:
        return run_and_print(study, report=False)
    except KeyboardInterrupt:
        raise
    except Exception as exc:
        first = first_line(exc)
        click.echo(f"Warning: no robustness matrix ({type(exc).__name__}: {first}); the study is fine: "
                   f"retry with `drivefx robustness {study}`.", err=True)
        return None


__all__ = ["robustness_after_compare", "robustness_command"]
