"""A results page (docs/results.md) whose every number comes from a committed study folder.

The page is prose written by hand around generated blocks::

    <!-- drivefx:begin ranking -->
    ... (written by this module; do not edit) ...
    <!-- drivefx:end ranking -->

:func:`render_blocks` computes every block from the study's committed files (``study.json``,
``summary.csv``, ``report/report.json``, ``robustness/matrix.json`` and, when present,
``sittings.csv``, the wall-time log of ``benchmarks/run_results_study.sh``).
:func:`update_page` rewrites the blocks of a page in place; :func:`stale_blocks` names the
blocks that no longer match, which is what the test that keeps docs/results.md honest
checks. The hand-written prose quotes none of the study's numbers, so none can drift from
the files (the erratum's prose quotes measurements of its own, each with the command that
gives it).

A paired block compares the study with a second one, named in its begin marker: a folder
beside the study (``results/paper-cpu-freeze`` for ``results/paper-cpu``)::

    <!-- drivefx:begin erratum paper-cpu-freeze -->

:func:`block_erratum` sets a corrected study's rows, seeds and readings beside those of the
study it corrects.

Repository tooling, not part of the package: it lives beside the benchmarks whose results
it also reads (``benchmarks/results/bench_ratios.json``).

Run it after ``drivefx report`` (and ``drivefx robustness``) of the committed study::

    python benchmarks/results_page.py results/paper-cpu docs/results.md
    python benchmarks/results_page.py results/paper-cpu docs/results.md --check
"""

from __future__ import annotations

import argparse
import csv
import math
import re
import statistics
import sys
from collections.abc import Callable, Mapping, Sequence
from datetime import datetime
from pathlib import Path
from typing import Any

from drivefx_core.errors import ConfigError
from drivefx_core.provenance import read_json
from drivefx_core.report.stats import aggregate
from drivefx_core.trialfolder import DIAGNOSTICS_FILE, PROGRESS_FILE, STATUS_FILE, UNTRAINED_FILE

FOCUS = "sam_msnet"  # the paper's arm: its claims are about this one
METRIC_NAMES = {"survival_s": "survival (s)", "return": "return"}
SITTINGS_FILE = "sittings.csv"
# a block's begin marker may name a second study, a folder beside the page's study (the erratum's
# study before the correction): <!-- drivefx:begin erratum paper-cpu-freeze -->
_BLOCK = re.compile(r"(?P<begin><!-- drivefx:begin (?P<name>[a-z_]+)(?: (?P<other>[\w.\-]+))? -->\n)(?P<body>.*?)"
                    r"(?P<end><!-- drivefx:end (?P=name) -->)", re.S)


# -- reading the study -----------------------------------------------------------------------

class StudyFiles:
    """The committed files of one study folder, read once."""

    def __init__(self, study: str | Path) -> None:
        self.path = Path(study)
        self.study = read_json(self.path / "study.json")
        self.report = read_json(self.path / "report" / "report.json")
        if not isinstance(self.study, dict) or not isinstance(self.report, dict):
            raise ConfigError(f"{str(self.path)!r} has no readable study.json and report/report.json; "
                              f"run `drivefx report {self.path}` first.")
        summary = self.path / "summary.csv"
        self.summary = list(csv.DictReader(summary.open(encoding="utf-8"))) if summary.is_file() else []
        self.matrix = read_json(self.path / "robustness" / "matrix.json")
        sittings = self.path / SITTINGS_FILE
        self.sittings = list(csv.DictReader(sittings.open(encoding="utf-8"))) if sittings.is_file() else []

    @property
    def arms(self) -> list[str]:
        return [a["label"] for a in self.report["arms"]]

    def arm_stats(self, metric: str, arm: str) -> dict[str, Any]:
        return self.report["metrics"][metric]["arms"][arm]

    def summary_row(self, label: str) -> dict[str, str]:
        for row in self.summary:
            if row["extractor"] == label:
                return row
        return {}


# -- formatting ------------------------------------------------------------------------------

def _num(x: Any, digits: int = 2) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    return f"{float(x):,.{digits}f}"


MIN_SEEDS_FOR_CI = 3  # as summary.md (drivefx_core.study seed_interval): 2 seeds give no honest interval


def _ci(est: Mapping[str, Any] | None, digits: int = 2, n: int | None = None) -> str:
    """``value [low, high]``, or the value and why there is no interval (also: ``n`` under 3 seeds)."""
    if not est:
        return "n/a"
    ci = est.get("ci95")
    if not ci or (n is not None and n < MIN_SEEDS_FOR_CI):
        return f"{_num(est.get('value'), digits)} (too few seeds for a CI)"
    return f"{_num(est['value'], digits)} [{_num(ci[0], digits)}, {_num(ci[1], digits)}]"


def _hours(seconds: float) -> str:
    return f"{seconds / 3600:.2f} h"


def _table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def _separable(ci: Sequence[float] | None, x: str, y: str, n: int | None = None) -> str:
    """Read a P(X > Y) interval: which arm is better, or not separable (``n``: the fewer seeds)."""
    if not ci or (n is not None and n < MIN_SEEDS_FOR_CI):
        return "too few seeds"
    if ci[0] > 0.5:
        return f"yes: {x} better"
    if ci[1] < 0.5:
        return f"yes: {y} better"
    return "not separable"


def _ranked(files: StudyFiles, metric: str = "survival_s") -> list[str]:
    """Arms by IQM, best first; arms without a finished seed last, in study order."""
    def key(a: str) -> float:
        v = files.arm_stats(metric, a)["iqm"]["value"]
        return -v if isinstance(v, (int, float)) and math.isfinite(v) and files.arm_stats(metric, a)["n_seeds"] \
            else math.inf
    return sorted(files.arms, key=key)


def _scored(files: StudyFiles) -> list[str]:
    """The arms with at least one finished seed."""
    return [a for a in files.arms if files.arm_stats("survival_s", a)["n_seeds"]]


# -- the blocks ------------------------------------------------------------------------------

def _status(report: Mapping[str, Any]) -> str:
    planned = sum(a["seeds_total"] for a in report["arms"])
    finished = sum(len(a["seeds_done"]) for a in report["arms"])
    if finished == planned:
        return f"**complete**, all {planned} trials finished"
    return (f"**in progress: {finished} of {planned} trials finished**; every number on this page is of the "
            "finished trials only, and the verdict is provisional")


def block_study(files: StudyFiles) -> str:
    """What was run: protocol, seeds, evaluation, commit, wall time."""
    st, rep = files.study, files.report
    cfg = st["config"]
    obs = cfg["env"]["config"].get("observation", {})
    done = {a: len(a_rec["seeds_done"]) for a_rec in rep["arms"] for a in [a_rec["label"]]}
    lines = [
        f"- Scenario `{st['scenario']}`, {st['steps']:,} steps per trial, seeds "
        f"{', '.join(str(s) for s in st['seeds'])}; frames "
        f"{'x'.join(str(v) for v in obs.get('observation_shape', []))} at {obs.get('scaling')} px/m, "
        f"races of {cfg['env']['config'].get('duration')} s.",
        f"- Evaluation: {rep['evaluation']['episodes']} races per trial on the fixed seeds "
        f"{rep['evaluation']['first_seed']:,}..{rep['evaluation']['first_seed'] + rep['evaluation']['episodes'] - 1:,}, "
        f"{'deterministic' if rep['evaluation']['deterministic'] else 'stochastic'} actions; the per-seed "
        "score is the mean over those races.",
        f"- Status: {_status(rep)}.",
        "- Finished seeds per arm: " + ", ".join(f"{a} {n}/{st_a}" for a, n, st_a in
                                                  ((a["label"], done[a["label"]], a["seeds_total"])
                                                   for a in rep["arms"])) + ".",
    ]
    if files.sittings:
        total = sum(float(r["wall_s"]) for r in files.sittings)
        commits = _commits(files)
        first = min(r["start"] for r in files.sittings)
        last = max(r["last_seen"] for r in files.sittings)
        lines.append(f"- Wall time: **{_hours(total)}** in {len(files.sittings)} sitting(s) on the 2-core "
                     f"machine, {first} to {last}, code at commit {', '.join(commits)} "
                     f"(`{SITTINGS_FILE}`: one row per sitting).")
    elif _commits(files):
        lines.append(f"- Code at commit {', '.join(_commits(files))}.")
    versions = st.get("versions", {})
    lines.append("- Versions: " + ", ".join(f"{k} {versions[k]}" for k in
                                            ("torch", "stable_baselines3", "highway_env", "drivefx")
                                            if k in versions) + ".")
    return "\n".join(lines) + "\n"


def _train_seconds(files: StudyFiles, arm: str) -> list[float]:
    """Training seconds of the arm's finished trials (report.json ``trials``)."""
    return [t["train_seconds"] for t in files.report["trials"]
            if t["label"] == arm and t.get("state") == "done" and t.get("train_seconds") is not None]


def block_ranking(files: StudyFiles) -> str:
    """Arms ranked by IQM survival, with IQM return, vs untrained and training time."""
    rows = []
    imp = files.report.get("baselines", {}).get("improvement_over_untrained", {})
    rank = 0
    for arm in _ranked(files):
        surv, ret = files.arm_stats("survival_s", arm), files.arm_stats("return", arm)
        if not surv["n_seeds"]:
            rows.append(["-", f"`{arm}`", 0, "no finished seed yet", "", "", "", ""])
            continue
        rank += 1
        vs = imp.get(arm, {}).get("survival_s", {})
        diff = {"value": vs.get("difference"), "ci95": vs.get("ci95")} if vs else None
        train = _train_seconds(files, arm)
        n = surv["n_seeds"]
        rows.append([rank, f"`{arm}`", n, _ci(surv["iqm"], n=n), _ci(ret["iqm"], 1, n=n),
                     f"x{_num(vs.get('ratio'))}" if vs else "n/a", _ci(diff, n=vs.get("n")) if diff else "n/a",
                     _endings(files.summary_row(arm)),
                     _num(sum(train) / len(train) / 60, 1) if train else "n/a"])
    return _table(["rank", "arm", "seeds", "survival s, IQM [95% CI]", "return, IQM [95% CI]",
                   "survival vs untrained", "trained - untrained, s [95% CI]",
                   "races ending in a crash / off the road", "train min per trial"], rows)


def _endings(row: Mapping[str, str]) -> str:
    """How an arm's evaluation races end (summary.csv: mean over seeds of each seed's rate)."""
    try:
        return f"{float(row['crash_rate']):.0%} / {float(row['off_road_rate']):.0%}"
    except (KeyError, ValueError):
        return "n/a"


def block_baselines(files: StudyFiles) -> str:
    """The baseline rows on the same races."""
    rows = []
    for b in files.report.get("baselines", {}).get("rows", []):
        m = b["metrics"]
        if m["survival_s"]["n_seeds"] == 1:  # the lane keeper is deterministic: one run, no interval
            surv, ret = _num(m["survival_s"]["mean"]["value"]), _num(m["return"]["mean"]["value"], 1)
        else:
            n = m["survival_s"]["n_seeds"]
            surv, ret = _ci(m["survival_s"]["mean"], n=n), _ci(m["return"]["mean"], 1, n=n)
        rows.append([b["label"], m["survival_s"]["n_seeds"], surv, ret])
    return _table(["baseline", "seeds", "survival s, mean [95% CI]", "return, mean [95% CI]"], rows)


def block_improvement(files: StudyFiles, focus: str = FOCUS) -> str:
    """P(focus > other) per metric, with its interval and a reading."""
    rows = []
    for metric in METRIC_NAMES:
        for p in files.report["metrics"][metric]["probability_of_improvement"]:
            if p["x"] != focus:
                continue
            n = _pair_seeds(files, metric, p["x"], p["y"])
            rows.append([METRIC_NAMES[metric], f"`{focus}` vs `{p['y']}`",
                         _ci({"value": p["p_x_better"], "ci95": p["ci95"]}, n=n),
                         _separable(p["ci95"], p["x"], p["y"], n)])
    if not rows:
        return f"(`{focus}` is not an arm of this study.)\n"
    return _table(["metric", "pair", f"P({focus} better) [95% CI]", "separable at 95%?"], rows)


def _pair_seeds(files: StudyFiles, metric: str, x: str, y: str) -> int:
    """The fewer finished seeds of two arms."""
    return min(files.arm_stats(metric, x)["n_seeds"], files.arm_stats(metric, y)["n_seeds"])


def _needed(p: Mapping[str, Any], stat: str, grid: Sequence[int]) -> str:
    need = p.get("seeds_needed")
    n = need.get(stat) if isinstance(need, Mapping) else need
    return f"more than {max(grid)}" if n is None else str(n)


def block_power(files: StudyFiles) -> str:
    """Seeds per arm that would separate each pair (bootstrap power, report.json seed_power)."""
    sp = files.report.get("seed_power", {})
    grid = sp.get("method", {}).get("grid") or [0]
    rows = []
    for metric in METRIC_NAMES:
        for p in sp.get("metrics", {}).get(metric, []):
            rows.append([METRIC_NAMES[metric], f"`{p['x']}` vs `{p['y']}`", _num(p["difference"]["iqm"]),
                         _needed(p, "iqm", grid), _needed(p, "mean", grid)])
    if not rows:
        return "(No pair of arms has 2 or more finished seeds.)\n"
    target = sp.get("method", {}).get("target_power")
    head = (f"Seeds per arm for {int(round(100 * target))}% power (95% CI of the difference excludes 0)"
            if target else "Seeds per arm needed")
    return _table(["metric", "pair", "observed IQM difference", f"{head}: IQM", "mean"], rows)


def _focus_claim(files: StudyFiles, metric: str, focus: str = FOCUS) -> tuple[str, list[str]]:
    """The paper's claim for ``focus`` in ``metric``, read off its P(improvement) intervals: the claim
    (supported, partly supported, contradicted, not separable, too few seeds) and its reasons."""
    scored = _scored(files)
    rank = _ranked(files, metric).index(focus) + 1
    pairs = [p for p in files.report["metrics"][metric]["probability_of_improvement"] if p["x"] == focus]
    readings = {p["y"]: _separable(p["ci95"], p["x"], p["y"], _pair_seeds(files, metric, p["x"], p["y"]))
                for p in pairs}
    better = [y for y, r in readings.items() if r.startswith(f"yes: {focus}")]
    worse = [y for y, r in readings.items() if r.startswith("yes:") and not r.startswith(f"yes: {focus}")]
    unsep = [y for y, r in readings.items() if r == "not separable"]
    few = [y for y, r in readings.items() if r == "too few seeds"]
    n = min(files.arm_stats(metric, a)["n_seeds"] for a in scored)
    if worse:
        claim = "contradicted"
    elif better and not unsep and not few:
        claim = "supported"
    elif better:
        claim = "partly supported"
    elif unsep:
        claim = f"not separable with {n} seeds"
    else:
        claim = "too few finished seeds to tell"
    parts = [f"rank {rank} of {len(scored)} arms with finished seeds, by IQM"]
    if better:
        parts.append("better than " + ", ".join(f"`{y}`" for y in better))
    if worse:
        parts.append("worse than " + ", ".join(f"`{y}`" for y in worse))
    if unsep:
        parts.append("not separable from " + ", ".join(f"`{y}`" for y in unsep))
    if few:
        parts.append("too few seeds against " + ", ".join(f"`{y}`" for y in few))
    return claim, parts


def block_verdict(files: StudyFiles, focus: str = FOCUS) -> str:
    """The paper's from-scratch claim, read off the intervals, and whether the study shows learning."""
    lines = []
    imp = files.report.get("baselines", {}).get("improvement_over_untrained", {})
    planned = sum(a["seeds_total"] for a in files.report["arms"])
    finished = sum(len(a["seeds_done"]) for a in files.report["arms"])
    if finished < planned:
        lines.append(f"- **Provisional: {finished} of {planned} trials have finished.** Every reading "
                     "below is of the finished ones only and may change when the study completes.")
    scored = _scored(files)
    if not scored:
        return "\n".join(lines + ["- No trial has finished yet."]) + "\n"
    best = _ranked(files)[0]
    vs = imp.get(best, {}).get("survival_s", {})
    if vs:
        ratio = vs.get("ratio")
        lines.append(f"- **Learning.** The best arm by IQM survival, `{best}`, survives x{_num(ratio)} as long "
                     f"as its untrained network (paired difference {_ci({'value': vs.get('difference'), 'ci95': vs.get('ci95')}, n=vs.get('n'))} s); "
                     + ("the study's target of x3 is met." if ratio is not None and ratio >= 3
                        else "below the study's target of x3."))
    if focus in scored:
        for metric in METRIC_NAMES:
            claim, parts = _focus_claim(files, metric, focus)
            lines.append(f"- **`{focus}` learns best from scratch, in {METRIC_NAMES[metric]}: {claim}.** "
                         + "; ".join(parts) + " (P(improvement) 95% CIs above).")
    return "\n".join(lines) + "\n"


def block_robustness(files: StudyFiles, metric: str = "survival_s") -> str:
    """Per arm: in-distribution IQM and the drop under each condition; the arm that degrades least."""
    mx = files.matrix
    if not isinstance(mx, dict):
        return "(This study has no robustness matrix yet: run `drivefx robustness` on it.)\n"
    rows = [r for r in mx["rows"] if r["metric"] == metric]
    arms = list(mx["arms"])
    conds = [c["id"] for c in mx["conditions"]]
    cell = {(r["arm"], r["condition"]): r for r in rows}
    out_rows = []
    for cid in conds:
        line = [f"`{cid}`"]
        for a in arms:
            r = cell.get((a, cid))
            if r is None:
                line.append("n/a")
            elif cid == "in_distribution":
                line.append(_ci({"value": r["iqm"], "ci95": _pair(r, "iqm")}, n=r["seeds"]))
            else:
                line.append(_ci({"value": r["drop_iqm"], "ci95": _pair(r, "drop")}, n=r["seeds"]))
        out_rows.append(line)
    table = _table(["condition (in-distribution: IQM; others: drop vs in-distribution, s)"]
                   + [f"`{a}`" for a in arms], out_rows)
    # degrades least: the mean over perturbation conditions at the top level of each arm's per-seed drop
    perturbed = [r for r in rows if r.get("perturbation") and r.get("level") not in (None, "")]
    top = max((int(r["level"]) for r in perturbed), default=0)
    per_seed: dict[str, dict[int, list[float]]] = {a: {} for a in arms}
    base = {a: cell[(a, "in_distribution")]["per_seed"] for a in arms if (a, "in_distribution") in cell}
    for r in perturbed:
        if int(r["level"]) != top or r["arm"] not in base:
            continue
        for s, v in r["per_seed"].items():
            if s in base[r["arm"]]:
                per_seed[r["arm"]].setdefault(int(s), []).append(base[r["arm"]][s] - v)
    mean_drop = {a: {s: sum(v) / len(v) for s, v in d.items()} for a, d in per_seed.items() if d}
    summary = ""
    if mean_drop:
        stats = aggregate(mean_drop, reps=int(mx.get("reps", 2000)))
        drops = {a: _estimate(stats[a].estimates["iqm"]) for a in mean_drop}
        order = sorted(mean_drop, key=lambda a: drops[a]["value"])
        imp = files.report.get("baselines", {}).get("improvement_over_untrained", {})
        gain = {a: imp.get(a, {}).get("survival_s", {}) for a in order} if metric == "survival_s" else {}
        summary_rows = []
        for a in order:
            row = [f"`{a}`", _ci(drops[a], n=len(mean_drop[a]))]
            if gain:
                g = gain[a]
                row.append(f"x{_num(g.get('ratio'))}" if g else "n/a")
            summary_rows.append(row)
        header = ["arm", f"mean drop at level {top}, s"] + (["in-distribution vs untrained"] if gain else [])
        summary = ("\nMean drop over every perturbation at level " f"{top}, per seed, then IQM over seeds "
                   "[95% CI] (smaller degrades less):\n\n"
                   + _table(header, summary_rows)
                   + "\n" + _robustness_reading(order, drops, {a: len(v) for a, v in mean_drop.items()}, gain))
    return table + summary


#: below this multiple of its untrained network's survival an arm has learned too little to lose
LEARNED_LITTLE = 1.5


def _robustness_reading(order: Sequence[str], drops: Mapping[str, Mapping[str, Any]], seeds: Mapping[str, int],
                        gain: Mapping[str, Mapping[str, Any]]) -> str:
    """The arm that degrades least, which arms its interval separates it from, and the floor caveat.

    When some arms learned little (under x1.5 their untrained network), the same reading is
    repeated over the arms that did learn: among those the comparison means something.
    """
    little = [a for a in order if gain.get(a) and gain[a].get("ratio") is not None
              and gain[a]["ratio"] < LEARNED_LITTLE]
    lines = [_least_drop_line(order, drops, seeds)]
    if little:
        lines.append("- " + ", ".join(f"`{a}`" for a in little)
                     + f" survive{'s' if len(little) == 1 else ''} under x{LEARNED_LITTLE} their untrained "
                     "network's time in-distribution: with little learned there is little to lose, so a small "
                     "drop there is not evidence of robustness.")
        learned = [a for a in order if a not in little]
        if len(learned) > 1:
            lines.append(_least_drop_line(learned, drops, seeds,
                                          among=f"Among the arms that learned (x{LEARNED_LITTLE} or more), "))
    return "\n".join(lines) + "\n"


def _least_drop_line(order: Sequence[str], drops: Mapping[str, Mapping[str, Any]], seeds: Mapping[str, int],
                     among: str = "") -> str:
    """``order[0]`` (smallest drop) against each other arm of ``order``, by their 95% intervals."""
    least = order[0]
    ci = drops[least].get("ci95")
    if len(order) < 2 or not ci or seeds[least] < MIN_SEEDS_FOR_CI:
        head = f"{among}smallest mean drop" if among else "Smallest mean drop"
        return (f"- {head}: `{least}`, {_ci(drops[least], n=seeds[least])} s "
                "(too few arms or seeds to separate it from the others).")
    apart, overlap, unread = [], [], []
    for a in order[1:]:
        other = drops[a].get("ci95")
        if not other or seeds[a] < MIN_SEEDS_FOR_CI:
            unread.append(f"`{a}` ({seeds[a]} seed{'s' if seeds[a] != 1 else ''})")
            continue
        (apart if other[0] > ci[1] else overlap).append(f"`{a}`")
    parts = []
    # separated = the two 95% intervals do not overlap: stricter than a test of the difference
    if apart:
        parts.append("its interval lies below that of " + ", ".join(apart))
    if overlap:
        parts.append("it overlaps that of " + ", ".join(overlap) + " (not separable with these seeds)")
    if unread:
        parts.append(", ".join(unread) + f" not compared (under {MIN_SEEDS_FOR_CI} seeds: no interval)")
    head = f"{among}degrades least" if among else "Degrades least"
    return f"- **{head}: `{least}`**, mean drop {_ci(drops[least], n=seeds[least])} s; " + "; ".join(parts) + "."


def _pair(r: Mapping[str, Any], key: str) -> list[float] | None:
    lo, hi = r.get(f"{key}_ci95_low"), r.get(f"{key}_ci95_high")
    return None if lo is None or hi is None else [lo, hi]


def _estimate(e: Any) -> dict[str, Any]:
    ci = getattr(e, "ci", None)
    return {"value": e.value, "ci95": list(ci) if ci is not None and all(math.isfinite(v) for v in ci) else None}


def block_cost(files: StudyFiles) -> str:
    """Measured training time per trial and per arm (the study's own trials)."""
    rows = []
    total = 0.0
    for t_arm in files.arms:
        secs = _train_seconds(files, t_arm)
        total += sum(secs)
        rows.append([f"`{t_arm}`", len(secs), _num(sum(secs) / len(secs) / 60, 1) if secs else "n/a",
                     _num(sum(secs) / 3600, 2)])
    rows.append(["all arms", sum(r[1] for r in rows), "", _num(total / 3600, 2)])
    return _table(["arm", "trials", "train min per trial (mean)", "train h, all seeds"], rows)


BENCH_RATIOS = Path(__file__).resolve().parent / "results" / "bench_ratios.json"
PAPER_STEPS = 5_000_000


def block_full_scale(files: StudyFiles) -> str:
    """What one paper-scale trial (150x150, 5M steps) costs on this CPU, from bench_ratios.json."""
    bench = read_json(BENCH_RATIOS) if BENCH_RATIOS.is_file() else None
    if not isinstance(bench, dict) or "end_to_end" not in bench:
        return "(No `benchmarks/results/bench_ratios.json` in this checkout: run `benchmarks/bench_ratios.py`.)\n"
    rows = []
    for r in bench["end_to_end"]["rows"]:
        d, f = r["defaults"]["steps_per_s"], r["speed"]["steps_per_s"]
        rows.append([f"`{r['extractor']}`", _num(d), _hours(PAPER_STEPS / d), _num(f),
                     _hours(PAPER_STEPS / f), r.get("settings", "")])
    obs = "x".join(str(v) for v in bench.get("obs_shape", [])[1:])
    return (f"End-to-end PPO on this CPU at {obs} (`benchmarks/results/bench_ratios.json`, run of "
            f"{bench.get('started', '?')}), one {PAPER_STEPS:,}-step trial:\n\n"
            + _table(["backbone", "SB3 defaults, steps/s", "trial", "drivefx speed options, steps/s", "trial",
                      "speed options chosen"], rows))


#: (log file, column, label) of the per-seed training medians in the ``learning`` block
LEARNING_COLUMNS: tuple[tuple[str, str, str], ...] = (
    (DIAGNOSTICS_FILE, "feature_scale", "feature scale"),
    (PROGRESS_FILE, "train/approx_kl", "approx KL"),
    (PROGRESS_FILE, "train/clip_fraction", "clip fraction"),
    (PROGRESS_FILE, "train/explained_variance", "explained variance"),
    (DIAGNOSTICS_FILE, "grad_ratio_first", "first layer grad/weight"),
)


def _median_after_warmup(rows: Sequence[Mapping[str, str]], column: str) -> float | None:
    """Median of ``column`` over a trial's updates after the first ``WARMUP_UPDATES`` (all of them
    in a trial too short to have more; None: not logged)."""
    from drivefx_core.report.diagnostics import WARMUP_UPDATES

    values = []
    for r in rows:
        try:
            v = float(r.get(column, "nan"))
        except ValueError:
            continue
        if math.isfinite(v):
            values.append(v)
    values = values[WARMUP_UPDATES:] or values
    return statistics.median(values) if values else None


def block_learning(files: StudyFiles) -> str:
    """Per seed: did it leave its untrained level, and how did its training go (its own logs)."""
    from drivefx_core.report.data import read_csv_rows
    from drivefx_core.report.diagnostics import WARMUP_UPDATES, first_layer_starved, learning_flags
    from drivefx_core.signalcheck import MIN_GRADIENT_RATIO

    rows = []
    for arm in files.arms:
        for t in sorted((t for t in files.report["trials"] if t["label"] == arm and t.get("state") == "done"),
                        key=lambda t: t["seed"]):
            folder = files.path / t["folder"]
            logs = {name: read_csv_rows(folder / name) for name in (PROGRESS_FILE, DIAGNOSTICS_FILE)}
            untrained = read_json(folder / UNTRAINED_FILE)
            before = untrained.get("mean_survival_s") if isinstance(untrained, dict) else None
            cells = []
            for name, column, _ in LEARNING_COLUMNS:
                v = _median_after_warmup(logs[name], column) if logs[name] else None
                cells.append("not logged" if v is None else f"{v:.2g}")
            starved, updates = first_layer_starved(logs[DIAGNOSTICS_FILE])
            cells.append(f"{starved} of {updates}" if updates else "not logged")
            flags = learning_flags(logs[PROGRESS_FILE], logs[DIAGNOSTICS_FILE])
            rows.append([f"`{arm}`", t["seed"], f"{_num(before)} -> {_num(t.get('mean_survival_s'))}", *cells,
                         "; ".join(flags) or "-"])
    note = (f"Each training column is the median over the seed's PPO updates after the first "
            f"{WARMUP_UPDATES} (`progress.csv`, `diagnostics.csv`); \"not logged\": the trial predates "
            "drivefx's per-update diagnostics. \"first layer starved\": the updates after the first in "
            f"which the first layer's gradient was below the signal check's {MIN_GRADIENT_RATIO:g} of its "
            "weights. \"could not learn?\" is the report's learning flags.\n\n")
    return note + _table(["arm", "seed", "survival s: untrained -> trained",
                          *(label for _, _, label in LEARNING_COLUMNS), "first layer starved (updates)",
                          "could not learn?"], rows)


def _device_names(files: StudyFiles) -> list[str]:
    """The CPUs (or GPUs) the study's finished trials trained on (each trial's status.json)."""
    names = set()
    for t in files.report["trials"]:
        speed = (read_json(files.path / t["folder"] / STATUS_FILE) or {}).get("speed") or {}
        if t.get("state") == "done" and speed.get("device_name"):
            names.add(speed["device_name"])
    return sorted(names)


def _commits(files: StudyFiles) -> list[str]:
    """The short commits the study's code ran at: its sittings' log, else what its trials
    recorded (``versions.json``'s ``drivefx_commit``), else none."""
    if files.sittings:
        return sorted({r["commit"][:7] for r in files.sittings})
    recorded = files.report.get("versions", {}).get("drivefx_commit", [])
    return sorted({c[:7] + ("-dirty" if c.endswith("-dirty") else "") for c in recorded if c != "none"})


def _provenance(files: StudyFiles) -> str:
    """Which study, how much of it finished, on which machine, at which code."""
    done = sum(len(a["seeds_done"]) for a in files.report["arms"])
    planned = sum(a["seeds_total"] for a in files.report["arms"])
    commits = _commits(files) or [f"drivefx {files.study.get('versions', {}).get('drivefx', '?')}"]
    return (f"`{files.path.name}`, {done} of {planned} trials finished, on "
            f"{', '.join(_device_names(files)) or 'an unrecorded device'}, code at {', '.join(commits)}")


def _then_now(a: str, b: str) -> str:
    return a if a == b else f"{a} -> {b}"


def block_erratum(files: StudyFiles, before: StudyFiles, focus: str = FOCUS) -> str:
    """A study against the one it corrects (``before``): every arm's row then and now, each seed's score
    (the same seeds and races), and the readings of the paper's arm against each other arm."""
    arms = before.arms + [a for a in files.arms if a not in before.arms]
    has = {id(s): set(s.arms) for s in (before, files)}

    def stats(s: StudyFiles, metric: str, arm: str) -> dict[str, Any]:
        return s.arm_stats(metric, arm) if arm in has[id(s)] else {"n_seeds": 0}

    lines = [f"Before: {_provenance(before)}. After: {_provenance(files)}. Same protocol, seeds and evaluation "
             "races; \"a -> b\" is before -> after, one number where both are equal.\n"]
    rows = []
    for arm in arms:
        cells = [f"`{arm}`"]
        for metric, digits in (("survival_s", 2), ("return", 1)):
            a, b = stats(before, metric, arm), stats(files, metric, arm)
            cells.append(_then_now(*(_ci(x.get("iqm"), digits, n=x["n_seeds"]) if x["n_seeds"] else "no seed"
                                     for x in (a, b))))
        gain = []
        for s in (before, files):
            vs = s.report.get("baselines", {}).get("improvement_over_untrained", {}).get(arm, {}).get("survival_s")
            gain.append(_ci({"value": vs.get("difference"), "ci95": vs.get("ci95")}, n=vs.get("n")) if vs else "n/a")
        cells.append(_then_now(*gain))
        cells.insert(1, _then_now(str(stats(before, "survival_s", arm)["n_seeds"]),
                                  str(stats(files, "survival_s", arm)["n_seeds"])))
        rows.append(cells)
    lines.append(_table(["arm", "seeds", "survival s, IQM [95% CI]", "return, IQM [95% CI]",
                         "trained - untrained, s [95% CI]"], rows))
    seeds = sorted({int(k) for s in (before, files) for arm in arms
                    for k in stats(s, "survival_s", arm).get("per_seed", {})})
    rows = []
    for arm in arms:
        per = [stats(s, "survival_s", arm).get("per_seed", {}) for s in (before, files)]
        rows.append([f"`{arm}`", *(f"{_num(per[0].get(str(k)))} -> {_num(per[1].get(str(k)))}" for k in seeds)])
    lines.append("Each seed's mean survival (s) over the evaluation races, before -> after:\n")
    lines.append(_table(["arm", *(f"seed {k}" for k in seeds)], rows))
    if focus in before.arms and focus in files.arms:
        rows = []
        for metric in METRIC_NAMES:
            readings = []
            for s in (before, files):
                pairs = {p["y"]: p for p in s.report["metrics"][metric]["probability_of_improvement"]
                         if p["x"] == focus}
                readings.append({y: (_ci({"value": p["p_x_better"], "ci95": p["ci95"]},
                                         n=_pair_seeds(s, metric, focus, y)),
                                     _separable(p["ci95"], focus, y, _pair_seeds(s, metric, focus, y)))
                                 for y, p in pairs.items()})
            for y in [a for a in arms if a != focus]:
                then, now = (r.get(y, ("n/a", "not an arm")) for r in readings)
                rows.append([METRIC_NAMES[metric], f"`{focus}` vs `{y}`", f"{then[0]}: {then[1]}",
                             f"{now[0]}: {now[1]}", "**yes**" if then[1] != now[1] else "no"])
        lines.append(_table(["metric", "pair", f"P({focus} better), before", "after", "reading changed?"], rows))
        for metric in METRIC_NAMES:
            (c0, _), (c1, _) = (_focus_claim(s, metric, focus) for s in (before, files))
            lines.append(f"- The paper's claim (`{focus}` learns best from scratch), in {METRIC_NAMES[metric]}: "
                         + (f"{c0}, unchanged." if c0 == c1 else f"**{c0} before, {c1} after.**"))
    return "\n".join(lines) + "\n"


# blocks that compare the study with a second one, named in their begin marker
PAIRED_BLOCKS: dict[str, Callable[[StudyFiles, StudyFiles], str]] = {
    "erratum": block_erratum,
}

BLOCKS: dict[str, Callable[[StudyFiles], str]] = {
    "study": block_study,
    "ranking": block_ranking,
    "baselines": block_baselines,
    "improvement": block_improvement,
    "power": block_power,
    "verdict": block_verdict,
    "learning": block_learning,
    "cost": block_cost,
    "robustness": block_robustness,
    "full_scale": block_full_scale,
}


# -- the page --------------------------------------------------------------------------------

def render_blocks(study: str | Path, before: str | Path | None = None) -> dict[str, str]:
    """Every block's text, from the study's committed files; with ``before``, the paired blocks too
    (the erratum: ``study`` against the study ``before`` it corrects)."""
    files = StudyFiles(study)
    blocks = {name: fn(files) for name, fn in BLOCKS.items()}
    if before is not None:
        other = StudyFiles(before)
        blocks.update({name: fn(files, other) for name, fn in PAIRED_BLOCKS.items()})
    return blocks


def _page_blocks(text: str) -> dict[str, re.Match]:
    return {m["name"]: m for m in _BLOCK.finditer(text)}


def _wanted(page: Path, have: Mapping[str, re.Match], study: str | Path) -> dict[str, str]:
    """What each block of the page should read: its own study's, or, for a paired block, against the
    study its marker names (a folder beside ``study``)."""
    unknown = sorted(set(have) - set(BLOCKS) - set(PAIRED_BLOCKS))
    if unknown:
        raise ConfigError(f"{page}: unknown generated block(s) {', '.join(unknown)}; "
                          f"known: {', '.join([*BLOCKS, *PAIRED_BLOCKS])}.")
    files = StudyFiles(study)
    want = {name: fn(files) for name, fn in BLOCKS.items() if name in have}
    for name in set(have) & set(PAIRED_BLOCKS):
        other = have[name]["other"]
        if not other:
            raise ConfigError(f"{page}: block {name!r} compares two studies and its marker names no second one; "
                              f"write <!-- drivefx:begin {name} FOLDER --> with FOLDER a study beside {study}.")
        other_path = files.path.parent / other
        if not (other_path / "study.json").is_file():
            raise ConfigError(f"{page}: block {name!r} compares with {str(other_path)!r}, which is not a study "
                              f"folder; put that study there (its files are committed) or fix the marker.")
        want[name] = PAIRED_BLOCKS[name](files, StudyFiles(other_path))
    return want


def stale_blocks(page: str | Path, study: str | Path) -> list[str]:
    """The blocks of ``page`` whose text differs from what the study's files give (empty: in step)."""
    have = _page_blocks(Path(page).read_text(encoding="utf-8"))
    want = _wanted(Path(page), have, study)
    return [name for name in have if have[name]["body"] != want[name]]


def update_page(page: str | Path, study: str | Path) -> list[str]:
    """Rewrite the generated blocks of ``page`` from ``study``; returns the names of those changed."""
    path = Path(page)
    text = path.read_text(encoding="utf-8")
    have = _page_blocks(text)
    want = _wanted(path, have, study)
    changed = [name for name in have if have[name]["body"] != want[name]]

    def repl(m: re.Match) -> str:
        return m["begin"] + want[m["name"]] + m["end"]

    path.write_text(_BLOCK.sub(repl, text), encoding="utf-8")
    return changed


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python benchmarks/results_page.py", description=__doc__.split("\n")[0])
    ap.add_argument("study", help="the committed study folder, e.g. results/paper-cpu")
    ap.add_argument("page", help="the page with generated blocks, e.g. docs/results.md")
    ap.add_argument("--check", action="store_true", help="change nothing; exit 1 when a block is out of date")
    args = ap.parse_args(argv)
    try:
        if args.check:
            stale = stale_blocks(args.page, args.study)
            if stale:
                print(f"{args.page}: out of date with {args.study}: {', '.join(stale)}; "
                      f"rerun without --check.", file=sys.stderr)
                return 1
            print(f"{args.page}: every generated block matches {args.study}.")
            return 0
        changed = update_page(args.page, args.study)
    except (ConfigError, OSError) as e:
        print(f"Error: {e}", file=sys.stderr)
        return 2
    print(f"{args.page}: {len(changed)} block(s) rewritten ({', '.join(changed) or 'none'}) "
          f"from {args.study} at {datetime.now().isoformat(timespec='seconds')}.")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())


__all__ = ["BLOCKS", "PAIRED_BLOCKS", "StudyFiles", "block_erratum", "render_blocks", "stale_blocks",
           "update_page"]
