"""Statistics and formatting: the summary table of a study (summary.csv, summary.md, rich)."""

from __future__ import annotations

import csv
import io
import math
import os
import statistics
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from drivefx_core.baselines import LABELS as SCRIPTED_LABELS
from drivefx_core.baselines import (
    UNTRAINED_FILE,
    paired_improvement,
    read_baselines,
)
from drivefx_core.errors import ConfigError
from drivefx_core.evaluation import Evaluation
from drivefx_core.provenance import (
    atomic_write_text,
    read_json,
)
from drivefx_core.study.folders import STUDY_FILE, SUMMARY_CSV, SUMMARY_MD, is_export
from drivefx_core.trial import read_result
from drivefx_core.trialfolder.checks import evaluation_problem, study_record_problem


def t95(df: int) -> float:
    """Two-sided 95% Student t quantile for ``df`` degrees of freedom (scipy)."""
    if df < 1:
        raise ValueError("df must be >= 1")
    from scipy.stats import t

    return float(t.ppf(0.975, df))


def mean_ci(values: Sequence[float]) -> tuple[float, tuple[float, float] | None]:
    """Mean and 95% t-interval over ``values`` (``None`` with fewer than 2 values)."""
    if not values:
        return math.nan, None
    m = float(statistics.fmean(values))
    if len(values) < 2:
        return m, None
    half = t95(len(values) - 1) * statistics.stdev(values) / math.sqrt(len(values))
    return m, (m - half, m + half)


#: fewer seeds than this: no interval (2 seeds made a t-interval 12.7 standard errors wide)
MIN_SEEDS_FOR_INTERVAL = 3


def seed_interval(values: Sequence[float]) -> tuple[float, tuple[float, float] | None]:
    """Mean over seeds and its 95% interval, by the report's method (one method for both).

    The percentile stratified bootstrap over seeds of ``drivefx_core.report.stats``
    (rliable, same resamples and random seed): the interval stays within the seeds'
    values, so survival is never negative. ``None`` with fewer than
    :data:`MIN_SEEDS_FOR_INTERVAL` seeds.
    """
    if not values:
        return math.nan, None
    m = float(statistics.fmean(values))
    if len(values) < MIN_SEEDS_FOR_INTERVAL:
        return m, None
    from drivefx_core.report.stats import aggregate  # scipy/arch load only here

    est = aggregate({"arm": dict(enumerate(values))})["arm"].estimates["mean"]
    return m, est.ci


@dataclass
class SummaryRow:
    label: str
    extractor: str
    pretrained: bool
    seeds_done: int
    seeds_total: int
    return_mean: float
    return_ci: tuple[float, float] | None
    survival_s_mean: float
    survival_s_ci: tuple[float, float] | None
    crash_rate: float
    off_road_rate: float
    train_time_s_mean: float
    per_seed: dict[int, dict[str, float]] = field(default_factory=dict)
    kind: str = "arm"  # arm | baseline (untrained network, random steering, lane keeper)
    #: arms: survival trained minus untrained, paired by seed (baselines.paired_improvement)
    vs_untrained: dict[str, Any] | None = None


@dataclass
class Summary:
    """One row per arm (extractor), computed from the trial folders of a study."""

    out: str
    scenario: str
    steps: int
    episodes: int
    rows: list[SummaryRow]  # the arms
    missing: list[dict[str, Any]]  # trials not done: label, seed, state, error, folder
    baselines: list[SummaryRow] = field(default_factory=list)  # drivefx_core.baselines

    def row(self, label: str) -> SummaryRow:
        for r in self.rows:
            if r.label == label:
                return r
        raise KeyError(label)

    CSV_FIELDS = (
        "extractor", "base_extractor", "pretrained", "seeds_done", "seeds_total",
        "return_mean", "return_ci95_low", "return_ci95_high",
        "survival_s_mean", "survival_s_ci95_low", "survival_s_ci95_high",
        "crash_rate", "off_road_rate", "train_time_s_mean", "not_done",
        "kind", "survival_vs_untrained_ratio", "survival_vs_untrained_diff_s",
        "survival_vs_untrained_diff_ci95_low", "survival_vs_untrained_diff_ci95_high",
    )

    def csv_rows(self) -> list[dict[str, Any]]:
        out = []
        for r in [*self.rows, *self.baselines]:
            missing = [f"seed {m['seed']}: {m['state']}" for m in self.missing if m["label"] == r.label]
            vs = r.vs_untrained or {}
            out.append({
                "extractor": r.label,
                "base_extractor": r.extractor,
                "pretrained": r.pretrained,
                "seeds_done": r.seeds_done,
                "seeds_total": r.seeds_total,
                "return_mean": _num(r.return_mean),
                "return_ci95_low": _ci(r.return_ci, 0),
                "return_ci95_high": _ci(r.return_ci, 1),
                "survival_s_mean": _num(r.survival_s_mean),
                "survival_s_ci95_low": _ci(r.survival_s_ci, 0),
                "survival_s_ci95_high": _ci(r.survival_s_ci, 1),
                "crash_rate": _num(r.crash_rate),
                "off_road_rate": _num(r.off_road_rate),
                "train_time_s_mean": _num(r.train_time_s_mean),
                "not_done": "; ".join(missing),
                "kind": r.kind,
                "survival_vs_untrained_ratio": _num(vs.get("ratio")),
                "survival_vs_untrained_diff_s": _num(vs.get("difference")),
                "survival_vs_untrained_diff_ci95_low": _ci(vs.get("ci95"), 0),
                "survival_vs_untrained_diff_ci95_high": _ci(vs.get("ci95"), 1),
            })
        return out

    def to_csv(self) -> str:
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=list(self.CSV_FIELDS), lineterminator="\n")
        w.writeheader()
        w.writerows(self.csv_rows())
        return buf.getvalue()

    def table_rows(self) -> list[list[str]]:
        """Display cells: extractor, seeds, return, survival, crash, off-road, train time, vs untrained."""
        out = []
        for r in [*self.rows, *self.baselines]:
            out.append([
                r.label,
                f"{r.seeds_done}/{r.seeds_total}",
                _fmt_ci(r.return_mean, r.return_ci, 2, r.seeds_done),
                _fmt_ci(r.survival_s_mean, r.survival_s_ci, 1, r.seeds_done),
                _pct(r.crash_rate),
                _pct(r.off_road_rate),
                "n/a" if math.isnan(r.train_time_s_mean) else _duration(r.train_time_s_mean),
                _fmt_vs(r.vs_untrained) if r.kind == "arm" else "baseline",
            ])
        return out

    HEADERS = ("extractor", "seeds done", "return (95% CI)", "survival s (95% CI)",
               "crash rate", "off-road rate", "train time", "survival vs untrained")

    def to_markdown(self) -> str:
        lines = [
            f"# Study summary: {self.scenario}, {self.steps:,} steps",
            "",
            f"Mean over seeds of each trial's evaluation ({self.episodes} episodes, deterministic "
            "actions, fixed evaluation seeds); 95% CI: percentile stratified bootstrap over seeds "
            f"(rliable, as in the report), given from {MIN_SEEDS_FOR_INTERVAL} seeds on: fewer are "
            "too few for an interval. Baseline rows (same races): each arm's network before training "
            "(untrained, one per seed), uniform random steering (one random stream per seed) and a "
            "scripted lane keeper on the true state (deterministic: one run). Survival vs untrained: "
            "ratio of mean survival, and trained minus untrained paired by seed with a 95% bootstrap CI.",
            "",
            "| " + " | ".join(self.HEADERS) + " |",
            "|" + "|".join("---" for _ in self.HEADERS) + "|",
        ]
        lines += ["| " + " | ".join(cells) + " |" for cells in self.table_rows()]
        if self.missing:
            lines += ["", "## Failed or missing trials", ""]
            for m in self.missing:
                err = f": {m['error']}" if m.get("error") else ""
                lines.append(f"- {m['label']} seed {m['seed']} ({m['folder']}): {m['state']}{err}")
        return "\n".join(lines) + "\n"

    #: the console table: (header, justify, keep, wrap); on a narrow terminal the lowest
    #: ``keep`` goes first, and the numbers that compare arms (return, survival) stay
    DISPLAY_COLUMNS = (
        ("extractor", "left", 9, False), ("seeds", "right", 6, False), ("return", "right", 8, True),
        ("survival s", "right", 8, True), ("crash", "right", 5, False), ("off-road", "right", 3, False),
        ("train time", "right", 2, False), ("vs untrained", "right", 4, True),
    )

    def display(self) -> tuple[str, list[list[str]], list[str]]:
        """The console table: title, rows (cells of :data:`DISPLAY_COLUMNS`) and footnotes.

        Short cells, so 80 columns hold the numbers: "too few seeds" is said once, in a
        footnote, instead of in every cell without an interval.
        """
        rows, few = [], set()
        for r in [*self.rows, *self.baselines]:
            if r.return_ci is None and r.seeds_done and not math.isnan(r.return_mean):
                few.add(r.seeds_done)
            rows.append([
                r.label, f"{r.seeds_done}/{r.seeds_total}",
                _fmt_ci(r.return_mean, r.return_ci, 2, None, short=True),
                _fmt_ci(r.survival_s_mean, r.survival_s_ci, 1, None, short=True),
                _pct(r.crash_rate), _pct(r.off_road_rate),
                "n/a" if math.isnan(r.train_time_s_mean) else _duration(r.train_time_s_mean),
                _fmt_vs(r.vs_untrained) if r.kind == "arm" else "baseline",
            ])
        notes = []
        if few:
            seeds = " or ".join(str(n) for n in sorted(few))
            notes.append(f"No 95% interval where {seeds} seed(s) are done: too few seeds for an interval "
                         f"(given from {MIN_SEEDS_FOR_INTERVAL} seeds on).")
        notes.append("return, survival: mean over seeds [95% CI]; vs untrained: survival ratio "
                     "(trained - untrained, paired by seed); details in summary.md.")
        title = f"{self.scenario}, {self.steps:,} steps, {self.episodes} eval episodes"
        return title, rows, notes

    def write(self) -> None:
        out = Path(self.out)
        atomic_write_text(out / SUMMARY_CSV, self.to_csv())
        atomic_write_text(out / SUMMARY_MD, self.to_markdown())

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _num(x: float) -> Any:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else repr(float(x))


def _ci(ci: tuple[float, float] | None, i: int) -> str:
    return "n/a" if ci is None else repr(float(ci[i]))


def _fmt_ci(m: float, ci: tuple[float, float] | None, nd: int, n: int | None = None, *,
            short: bool = False) -> str:
    if math.isnan(m):
        return "n/a"
    if ci is None and short:  # the console table says "too few seeds" once, below it
        return f"{m:.{nd}f}"
    if ci is None:
        return f"{m:.{nd}f} (n={n}: too few seeds for an interval)" if n else f"{m:.{nd}f} (CI n/a)"
    return f"{m:.{nd}f} [{ci[0]:.{nd}f}, {ci[1]:.{nd}f}]"


def _fmt_vs(vs: dict[str, Any] | None) -> str:
    if not vs or vs.get("difference") is None:
        return "n/a"
    ratio = "n/a" if vs.get("ratio") is None else f"x{vs['ratio']:.1f}"
    ci = vs.get("ci95")
    diff = f"{vs['difference']:+.1f} s" + (f" [{ci[0]:+.1f}, {ci[1]:+.1f}]" if ci else "")
    return f"{ratio} ({diff})"


def _pct(x: float) -> str:
    return "n/a" if math.isnan(x) else f"{100 * x:.0f}%"


def _duration(s: float) -> str:
    if s < 120:
        return f"{s:.1f} s"
    if s < 7200:
        return f"{s / 60:.1f} min"
    return f"{s / 3600:.1f} h"


def summarize(out: str | os.PathLike) -> Summary:
    """The summary of the study in ``out``, read from its trial folders.

    In a study's results-only copy (``drivefx export``) a trial is done on its evaluation
    alone: the copy holds no models to verify.
    """
    out = Path(out)
    models = not is_export(out)
    study = read_json(out / STUDY_FILE)
    if study is None or study_record_problem(study):
        raise ConfigError(f"{str(out)!r} is not a study folder (no readable study.json).")
    rows: list[SummaryRow] = []
    baselines: list[SummaryRow] = []
    missing: list[dict[str, Any]] = []
    for arm in study.get("arms", []):
        label = arm["label"]
        trials = [t for t in study.get("trials", []) if t["label"] == label]
        per_seed: dict[int, dict[str, float]] = {}
        for t in trials:
            folder = out / t["folder"]
            res = read_result(folder, label, arm["extractor"], t["seed"], model=models)
            if res.done and res.evaluation is not None:
                per_seed[t["seed"]] = {**res.evaluation, "train_seconds": res.train_seconds or math.nan}
            else:
                missing.append({"label": label, "seed": t["seed"], "state": res.state,
                                "error": res.error, "folder": t["folder"]})
        row = _summary_row(label, arm["extractor"], bool(arm.get("pretrained")), per_seed, len(trials))
        untrained = _untrained_per_seed(out, trials)
        if untrained:
            row.vs_untrained = paired_improvement(
                {s: v["mean_survival_s"] for s, v in per_seed.items()},
                {s: v["mean_survival_s"] for s, v in untrained.items()})
            baselines.append(_summary_row(f"untrained {label}", arm["extractor"], row.pretrained,
                                          untrained, len(trials), kind="baseline"))
        rows.append(row)
    for name, runs in read_baselines(out).items():
        if name in SCRIPTED_LABELS:
            per = {s: Evaluation.from_dict(ev).aggregates() for s, ev in runs.items() if "per_episode" in ev}
            baselines.append(_summary_row(SCRIPTED_LABELS[name], name, False, per, len(runs), kind="baseline"))
    cfg = study.get("config", {})
    return Summary(
        out=str(out), scenario=study.get("scenario", "?"), steps=int(study.get("steps", 0)),
        episodes=int(cfg.get("eval", {}).get("episodes", 0)), rows=rows, missing=missing,
        baselines=baselines,
    )


def _summary_row(label: str, extractor: str, pretrained: bool, per_seed: dict[int, dict[str, float]],
                 total: int, kind: str = "arm") -> SummaryRow:
    vals = list(per_seed.values())
    r_mean, r_ci = seed_interval([v["mean_return"] for v in vals])  # the report's method
    s_mean, s_ci = seed_interval([v["mean_survival_s"] for v in vals])
    return SummaryRow(
        label=label, extractor=extractor, pretrained=pretrained, seeds_done=len(vals), seeds_total=total,
        return_mean=r_mean, return_ci=r_ci, survival_s_mean=s_mean, survival_s_ci=s_ci,
        crash_rate=mean_ci([v["crash_rate"] for v in vals])[0],
        off_road_rate=mean_ci([v["off_road_rate"] for v in vals])[0],
        train_time_s_mean=mean_ci([v["train_seconds"] for v in vals if "train_seconds" in v])[0],
        per_seed=per_seed, kind=kind,
    )


def _untrained_per_seed(out: Path, trials: Sequence[Mapping[str, Any]]) -> dict[int, dict[str, float]]:
    """Seed -> aggregates of each trial's step-0 evaluation (evaluation_untrained.json)."""
    per: dict[int, dict[str, float]] = {}
    for t in trials:
        ev = read_json(out / t["folder"] / UNTRAINED_FILE)
        if isinstance(ev, dict) and ev.get("per_episode") and evaluation_problem(ev) is None:
            per[int(t["seed"])] = Evaluation.from_dict(ev).aggregates()
    return per
