"""``drivefx report STUDY``: figures, statistics and a self-contained HTML page of a study."""

from __future__ import annotations

import click

from drivefx_core.cli.common import positive_int
from drivefx_core.errors import ConfigError


@click.command("report")
@click.argument("study")
@click.option("--out", metavar="DIR", help="Report folder (default STUDY/report).")
@click.option("--media", "record", is_flag=True, default=False,
              help="First replay one evaluation episode per extractor (loads its model.zip) and record "
                   "the GIFs and attention maps in STUDY/media/ (compare does this itself).")
@click.option("--no-media", is_flag=True, default=False,
              help="Leave the attention maps and episode animations out.")
@click.option("--reps", metavar="N", help="Bootstrap resamples per confidence interval (default 2000).")
def report_command(study, out, record, no_media, reps):
    """Write the report of the study folder STUDY (the --out of a drivefx compare).

    Learning curves (paper Fig. 6/7), survival time per seed (Fig. 8), mean / median /
    IQM with stratified-bootstrap 95% CIs, probability of improvement, parameters,
    FLOPs and latency, spatial-attention maps and one evaluation episode per extractor
    as a GIF, in STUDY/report/index.html (self-contained), report.md and report.json.
    It reads the study's files only (no episode is played, no network built): the same
    files give the same report. Failed or missing trials and missing data are listed, not fatal.
    """
    from drivefx_core.report import build_report
    from drivefx_core.report.stats import DEFAULT_REPS

    if out is not None and not out.strip():  # '' would mean the current folder: six files land there
        raise ConfigError("--out is empty; pass a folder for the report, or leave --out out for "
                          "STUDY/report.")
    n = positive_int(reps, "--reps") or DEFAULT_REPS
    if record and no_media:
        raise ConfigError("--media records the media and --no-media leaves them out; pass one of them.")
    if record:
        from drivefx_core.report.media import record_media

        record_media(study, log=lambda msg: click.echo(f"  {msg}", err=True))
    rep = build_report(study, out, media=not no_media, reps=n,
                       log=lambda msg: click.echo(f"  {msg}", err=True))
    for w in rep.warnings:
        click.echo(f"Warning: {w}")
    click.echo(f"Report: {rep.html} (also report.md, report.json and {len(rep.files) - 3} figure file(s) "
               f"in {rep.out})")


@click.command("export")
@click.argument("study")
@click.argument("dest")
@click.option("--no-report", is_flag=True, default=False, help="Leave STUDY/report/ out.")
def export_command(study, dest, no_report):
    """Copy the small files of study folder STUDY into DEST (e.g. results/NAME), to commit them.

    study.json, summary.csv/md, baselines.json, report/, and per trial config.json,
    versions.json, status.json, command.txt, evaluation.json, evaluation_untrained.json,
    eval_curve.csv, progress.csv (error.txt if any). No models or checkpoints:
    `drivefx report DEST` rebuilds the report from these files alone.
    """
    from drivefx_core.export import export_study

    files = export_study(study, dest, report=not no_report)
    size = sum(f.stat().st_size for f in files)
    click.echo(f"Exported {len(files)} file(s), {size / 1e6:.1f} MB, to {dest}; rebuild its report with "
               f"`drivefx report {dest}`.")


__all__ = ["export_command", "report_command"]
