"""``build_report``: every figure, table and number of a study, in ``STUDY/report/``.

Files written (``docs/reports.md``)::

    report/index.html            one self-contained page (images and GIFs embedded as base64)
    report/report.md             the same in Markdown, linking the PNG/GIF files beside it
    report/report.json           every number shown, the figures' contents, warnings, missing trials
    report/learning_curves.png   return vs environment steps, one line per arm (Fig. 6/7)
    report/scores.png            survival time and return per seed, per arm (Fig. 8)
    report/attention_<arm>.png   SAM maps over observations (arms with SpatialAttention)
    report/episode_<arm>.gif     one evaluation episode of the arm's trained model
"""

from __future__ import annotations

import os
import statistics
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from drivefx_core.errors import first_line
from drivefx_core.numbers import check_positive_int
from drivefx_core.provenance import atomic_write_json
from drivefx_core.report.baselines import baseline_section
from drivefx_core.report.data import StudyData, TrialData, load_study
from drivefx_core.report.power import method as power_method
from drivefx_core.report.power import seed_power
from drivefx_core.report.stats import DEFAULT_REPS, METRICS, MetricStats, metric_stats
from drivefx_core.study import check_out_dir

REPORT_DIR = "report"
REPORT_FORMAT = 1
MIN_SEEDS = 3


@dataclass
class Report:
    """What :func:`build_report` wrote: the folder, its files, the warnings, ``report.json``'s dict."""

    out: Path
    files: list[Path]
    warnings: list[str]
    data: dict[str, Any] = field(default_factory=dict)

    @property
    def html(self) -> Path:
        return self.out / "index.html"


def _trial_record(t: TrialData) -> dict[str, Any]:
    rec: dict[str, Any] = {"label": t.label, "extractor": t.extractor, "seed": t.seed, "state": t.state,
                           "reason": t.reason, "folder": t.rel_folder}
    if t.done:
        eps = t.episodes
        rec.update(
            episodes=len(eps),
            eval_seeds=[int(e["seed"]) for e in eps],
            mean_return=statistics.fmean(float(e["episode_return"]) for e in eps),
            mean_survival_s=statistics.fmean(float(e["survival_s"]) for e in eps),
            crash_rate=statistics.fmean(float(bool(e.get("crashed"))) for e in eps),
            off_road_rate=statistics.fmean(float(bool(e.get("off_road"))) for e in eps),
            train_seconds=t.status.get("train_seconds"),
            timesteps=t.status.get("timesteps"),
        )
    return rec


def _warnings(study: StudyData, stats: dict[str, MetricStats]) -> list[str]:
    out = list(study.header_mismatches())
    out += [w + "." for t in study.trials for w in t.warnings]
    few = [(a.label, len(a.done)) for a in study.arms if 0 < len(a.done) < MIN_SEEDS]
    if few:
        lst = ", ".join(f"{label} {n}" for label, n in few)
        out.append(
            f"Fewer than {MIN_SEEDS} seeds: finished seeds per extractor: {lst}. Confidence intervals "
            f"from so few seeds are unreliable (with 2 seeds the bootstrap interval is just the range "
            f"of the 2 values); run at least {MIN_SEEDS} seeds (compare --seeds) before drawing conclusions."
        )
    empty = [a.label for a in study.arms if not a.done]
    if empty:
        out.append(f"No finished seed at all for: {', '.join(empty)}; these extractors have no scores.")
    missing = study.missing
    if missing:
        lst = "; ".join(f"{t.label} seed {t.seed} ({t.state}: {t.reason})" for t in missing)
        out.append(f"{len(missing)} trial(s) failed or missing, left out of every number: {lst}.")
    for metric, (_, what) in METRICS.items():
        ms = stats[metric]
        pairs: dict[tuple[str, str], list[str]] = {}
        for statistic in ("mean", "iqm"):
            for p in ms.overlaps.get(statistic, []):
                pairs.setdefault(p, []).append("IQM" if statistic == "iqm" else statistic)
        if pairs:
            lst = "; ".join(f"{x} vs {y} ({', '.join(s)})" for (x, y), s in pairs.items())
            out.append(f"The 95% confidence intervals of the {what} overlap for {lst}: "
                       "the data do not establish which of these is better.")
    diff = {k: v for k, v in study.versions().items() if len(v) > 1}
    if diff:
        lst = "; ".join(f"{k}: {', '.join(v)}" for k, v in diff.items())
        out.append(f"Trials ran with different versions ({lst}); results may not be comparable.")
    return out


def default_report_dir(study: str | os.PathLike) -> Path:
    return Path(study).expanduser() / REPORT_DIR


def build_report(
    study: str | os.PathLike,
    out: str | os.PathLike | None = None,
    *,
    media: bool = True,
    reps: int = DEFAULT_REPS,
    latency_reps: int | None = None,
    seed: int = 0,
    log: Callable[[str], None] | None = None,
) -> Report:
    """Write the report of the study folder ``study`` into ``out`` (default ``STUDY/report``).

    The report only reads the study's files: it runs no environment step and builds no
    network, so the same files give the same report.md and report.json, byte for byte.
    What it needs is recorded when the work is done (costs at planning in study.json,
    scripted baselines by compare in baselines.json, media by :func:`record_media`);
    what is missing is shown as missing, with the command that records it.

    :param media: show the recorded GIFs and attention maps (``STUDY/media/``; ``False``:
        left out, as ``--no-media``).
    :param reps: bootstrap resamples for every confidence interval.
    :param latency_reps: ignored (kept for callers of older versions): latency is measured
        once at planning, not when a report is built.
    :param seed: seed of the bootstrap resampling.
    Raises ``ConfigError`` when ``study`` is not a study folder; a failed or missing
    trial is reported, never raised.
    """
    from drivefx_core.report.cost import arm_costs
    from drivefx_core.report.document import write_documents
    from drivefx_core.report.figures import learning_curves_figure, save, scores_figure
    from drivefx_core.report.media import copy_media, media_command, read_media
    say = log or (lambda _msg: None)
    check_positive_int(reps, "reps")
    data = load_study(study)
    out_p = Path(out).expanduser() if out is not None else data.path / REPORT_DIR
    check_out_dir(out_p, what="report folder")
    files: list[Path] = []

    say("statistics (stratified bootstrap)")
    stats = metric_stats(data.arms, reps=reps, seed=seed)
    warnings = _warnings(data, stats)

    say("baselines (untrained, random steering, lane keeper)")
    baselines, base_warnings = baseline_section(data, reps, seed, say)
    warnings += base_warnings
    say("seeds needed per comparison (bootstrap power)")
    power = {m: seed_power({label: a.per_seed for label, a in stats[m].arms.items()}, seed=seed)
             for m in METRICS}

    say("cost of each extractor")
    costs = arm_costs(data)
    for label, c in costs.items():
        if "error" in c:
            warnings.append(f"No cost for {label}: {c['error']}")
        elif "missing" in c:
            warnings.append(f"No cost for {label}: {c['missing']}; `{c['command']}` measures it on this machine.")

    say("figures")
    figures: dict[str, Any] = {}
    fig, meta = learning_curves_figure(data.arms, reps=reps)
    save(fig, out_p / "learning_curves.png")
    figures["learning_curves"] = {**meta, "file": "learning_curves.png"}
    fig, meta = scores_figure(data.arms, stats)
    save(fig, out_p / "scores.png")
    figures["scores"] = {**meta, "file": "scores.png"}
    files += [out_p / "learning_curves.png", out_p / "scores.png"]

    say("learning diagnostics (from the trials' files)")
    from drivefx_core.report.diagnostics import diagnostics_figure, diagnostics_record

    diagnostics = diagnostics_record(data)
    diag_file = diagnostics_figure(diagnostics, out_p)
    if diag_file:
        diagnostics["figure"] = diag_file
        files.append(out_p / diag_file)
    for arm in diagnostics["arms"]:
        arm.pop("curves")  # in the figure; report.json keeps the per-arm numbers

    media_rec: dict[str, Any] | str = "skipped (--no-media)"
    if media:
        recorded = read_media(data)
        if recorded is None and not any(t.model_path is not None for t in data.trials if t.done):
            media_rec = ("not recorded, and no finished trial has a model.zip to replay (an export keeps "
                         "none: record them in the source study)")
            warnings.append(f"No animation or attention map: {media_rec}.")
        elif recorded is None:
            media_rec = (f"not recorded (no {data.path.name}/media/media.json); `{media_command(data.path)}` "
                         "replays one evaluation episode per extractor")
            warnings.append(f"No animation or attention map: {media_rec}.")
        else:
            media_rec = recorded["arms"]
            warnings += [w for w in recorded.get("warnings", []) if isinstance(w, str)]
            files += copy_media(data, recorded, out_p)
            figures.update(recorded.get("figures") or {})

    from drivefx_core.report.robustness import robustness_record

    robustness, rob_files = robustness_record(data.path, out_p)  # None without drivefx robustness
    files += rob_files

    ev = data.eval_settings
    record: dict[str, Any] = {
        "format": REPORT_FORMAT,
        "study": str(data.path),
        "scenario": data.scenario,
        "steps": data.steps,
        "seeds": data.seeds,
        "evaluation": {**ev, "seeds": _eval_seeds(data)},
        "arms": [
            {"label": a.label, "extractor": a.extractor, "pretrained": a.pretrained, "folder": a.folder,
             "seeds_done": [t.seed for t in a.done], "seeds_total": len(a.trials)}
            for a in data.arms
        ],
        "versions": data.versions(),
        "statistics": {
            "per_seed_score": "mean over the trial's final evaluation episodes (evaluation.json per_episode)",
            "aggregates": "over per-seed scores: mean (rliable.metrics.aggregate_mean), median "
                          "(numpy.median over seeds), IQM (rliable.metrics.aggregate_iqm)",
            "ci": f"{int(100 * 0.95)}% percentile stratified bootstrap over seeds "
                  "(rliable.library.get_interval_estimates)",
            "probability_of_improvement": "rliable.metrics.probability_of_improvement, bootstrap CI",
            "reps": reps,
            "bootstrap_seed": seed,
        },
        "metrics": {k: v.to_dict() for k, v in stats.items()},
        "baselines": baselines,
        "seed_power": {"method": power_method(), "metrics": power},
        "trials": [_trial_record(t) for t in data.trials],
        "missing": [{"label": t.label, "seed": t.seed, "state": t.state, "reason": t.reason,
                     "folder": t.rel_folder} for t in data.missing],
        "cost": costs,
        "diagnostics": diagnostics,
        "figures": figures,
        "media": media_rec,
        "warnings": warnings,
        **({"robustness": robustness} if robustness else {}),
        "notices": list(data.record.get("notices", [])),
        "commands": data.record.get("commands", []),
    }
    say("documents")
    files += write_documents(record, out_p)
    atomic_write_json(out_p / "report.json", record)
    files.append(out_p / "report.json")
    return Report(out=out_p, files=files, warnings=warnings, data=record)


def _eval_seeds(data: StudyData) -> list[int]:
    for t in data.trials:
        if t.done:
            return [int(e["seed"]) for e in t.episodes]
    seeds = (data.config.get("eval") or {})
    n, first = seeds.get("episodes"), seeds.get("first_seed")
    return [int(first) + i for i in range(int(n))] if n and first is not None else []


def report_after_compare(study: str | os.PathLike, echo: Callable[[str], None] | None = None) -> Report | None:
    """The report at the end of ``drivefx compare``: never raises (a warning line instead)."""
    import click

    say = echo or (lambda msg: click.echo(msg, err=True))
    try:
        from drivefx_core.report.media import media_outdated, record_media

        if media_outdated(load_study(study)):  # the compare's work: one replayed episode per arm
            record_media(study)
        rep = build_report(study)
    except KeyboardInterrupt:
        raise
    except Exception as exc:
        first = first_line(exc)
        say(f"Warning: the report could not be written ({type(exc).__name__}: {first}); "
            f"the study is fine: retry with `drivefx report {study}`.")
        return None
    n = len(rep.warnings)
    click.echo(f"Report: {rep.html}" + (f" ({n} warning(s) inside)" if n else ""))
    return rep


__all__ = ["REPORT_DIR", "Report", "build_report", "default_report_dir", "report_after_compare"]
