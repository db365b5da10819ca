"""The robustness matrix from its cells: per arm x condition, IQM and mean over seeds with
95% stratified-bootstrap CIs and the drop against in-distribution (``matrix.json``,
``matrix.csv``); :func:`read_matrix` reads it back (the report's Robustness section).
"""

from __future__ import annotations

import csv
import io
import math
import os
import statistics
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import drivefx_core.robustness.perturbations as P
from drivefx_core.errors import ConfigError
from drivefx_core.provenance import (
    atomic_write_json,
    atomic_write_text,
    fingerprint,
    now_iso,
    read_json,
)
from drivefx_core.robustness.cells import cached_cell, cell_path
from drivefx_core.robustness.conditions import (
    IN_DISTRIBUTION,
    Condition,
    TrialRun,
    parse_condition,
)
from drivefx_core.robustness.plan import ROBUSTNESS_DIR, RobustnessPlan
from drivefx_core.scenarios import list_scenarios

MATRIX_FORMAT = 1
METRICS = {"survival_s": "survival_s", "return": "episode_return"}


def _score(episodes: Sequence[Mapping[str, Any]], key: str) -> float:
    return float(statistics.fmean(float(e[key]) for e in episodes))


def write_matrix(plan: RobustnessPlan, *, reps: int | None = None, run: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Read the plan's cells and write ``matrix.json`` and ``matrix.csv``; return the JSON dict."""
    from drivefx_core.report.stats import DEFAULT_REPS, aggregate

    reps = reps or (read_matrix(plan.study) or {}).get("reps") or DEFAULT_REPS  # a rerun keeps its reps
    arms = list(dict.fromkeys(t["label"] for t in plan.trials))
    conds = _matrix_conditions(plan)
    scores: dict[str, dict[str, dict[str, dict[int, float]]]] = {}  # cond -> metric -> arm -> seed
    episodes_used: dict[str, int] = {}
    for t in plan.trials:
        trial: TrialRun = t["trial"]
        seeds = trial.eval_seeds(plan.episodes)
        for c in conds:
            eps = cached_cell(cell_path(plan.out, t["folder"], t["seed"], c), trial, c, seeds)
            if eps is None:
                continue
            episodes_used[c.id] = len(seeds)
            for metric, key in METRICS.items():
                scores.setdefault(c.id, {}).setdefault(metric, {}).setdefault(t["label"], {})[t["seed"]] = \
                    _score(eps, key)
    trial0: TrialRun = plan.trials[0]["trial"]
    conds = [c for c in conds if c.id in scores]  # conditions without any cell: not in the matrix
    conditions = [{"id": c.id, "kind": _kind(c), **c.parameters(trial0.scenario)} for c in conds]
    inputs = fingerprint({"scores": scores, "conditions": conditions, "arms": arms, "reps": reps,
                          "episodes": episodes_used})
    old = read_matrix(plan.study)
    if old is not None and old.get("inputs") == inputs:  # same cells, same statistics: nothing to redo
        if run:
            old["run"] = dict(run)
            atomic_write_json(plan.out / "matrix.json", old)
        return old
    rows = []
    ident = scores.get(IN_DISTRIBUTION, {})
    # bootstrap once per arm and metric for in-distribution (~0.35 s per call at 2000 resamples)
    base_stats = {m: aggregate({a: ident.get(m, {}).get(a, {}) for a in arms}, reps=reps) for m in METRICS}
    for c in conds:
        for metric in METRICS:
            per_arm = scores.get(c.id, {}).get(metric, {})
            base = ident.get(metric, {})
            if c.id == IN_DISTRIBUTION:
                stats = base_stats[metric]
                drop_stats = aggregate({a: {s: 0.0 for s in per_arm.get(a, {})} for a in arms}, reps=1)
            else:
                stats = aggregate({a: per_arm.get(a, {}) for a in arms}, reps=reps)
                drops = {a: {s: base[a][s] - v for s, v in per_arm.get(a, {}).items() if s in base.get(a, {})}
                         for a in arms}
                drop_stats = aggregate(drops, reps=reps)
            for a in arms:
                st, ds = stats[a], drop_stats[a]
                iqm, mean = st.estimates["iqm"], st.estimates["mean"]
                d_iqm = ds.estimates["iqm"]
                b = base_stats[metric][a].estimates["iqm"].value
                rel = d_iqm.value / abs(b) if _finite(b) and b != 0 and _finite(d_iqm.value) else math.nan
                rows.append({
                    "arm": a, "condition": c.id, "kind": _kind(c), "scenario": c.scenario or "",
                    "perturbation": c.perturbation or "", "level": "" if c.level is None else c.level,
                    "metric": metric, "seeds": st.n_seeds, "episodes": episodes_used.get(c.id, 0),
                    "iqm": iqm.value, "iqm_ci95_low": _lo(iqm.ci), "iqm_ci95_high": _hi(iqm.ci),
                    "mean": mean.value, "mean_ci95_low": _lo(mean.ci), "mean_ci95_high": _hi(mean.ci),
                    "drop_iqm": d_iqm.value, "drop_ci95_low": _lo(d_iqm.ci), "drop_ci95_high": _hi(d_iqm.ci),
                    "relative_drop": rel,
                    "per_seed": {str(s): v for s, v in sorted(st.per_seed.items())},
                })
    record = {
        "format": MATRIX_FORMAT,
        "created": now_iso(),
        "study": str(plan.study),
        "scenario": trial0.scenario,
        "arms": arms,
        "seeds": sorted({t["seed"] for t in plan.trials}),
        "conditions": conditions,
        "episodes": plan.episodes or trial0.config.eval.episodes,
        "eval_seeds": trial0.eval_seeds(plan.episodes),
        "deterministic": trial0.config.eval.deterministic,
        "statistics": {
            "per_seed_score": "mean over the cell's episodes (the trial's fixed evaluation seeds)",
            "iqm": "rliable.metrics.aggregate_iqm over seeds, 95% percentile stratified bootstrap CI "
                   f"(rliable.library.get_interval_estimates, {reps} resamples, RandomState(0))",
            "drop": "IQM over seeds of (in-distribution score - condition score), paired by seed, "
                    "same bootstrap; relative_drop = drop IQM / |in-distribution IQM|",
        },
        "reps": reps,
        "notices": list(plan.notices),
        "run": dict(run or {}),
        "inputs": inputs,
        "rows": [{k: _clean(v) for k, v in r.items()} for r in rows],
    }
    plan.out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(plan.out / "matrix.json", record)
    atomic_write_text(plan.out / "matrix.csv", _csv(rows))
    return record


def condition_from_id(cid: str) -> Condition:
    """The :class:`Condition` of an id (``scenario=merge+delay=1``)."""
    if cid == IN_DISTRIBUTION:
        return Condition()
    parts = cid.split("+")
    scenario = parts[0].partition("=")[2] if parts[0].startswith("scenario=") else None
    return parse_condition(scenario, [p for p in parts if not p.startswith("scenario=")])


def _order(c: Condition) -> tuple:
    names = [s.name for s in list_scenarios()]
    perts = list(P.PERTURBATIONS)
    return (bool(c.perturbations), names.index(c.scenario) if c.scenario else -1,
            [(perts.index(n), lv) for n, lv in c.perturbations])


def _matrix_conditions(plan: RobustnessPlan) -> list[Condition]:
    """The plan's conditions and those of the matrix already written (a filtered run extends it)."""
    conds = list(plan.conditions)
    old = read_matrix(plan.study) or {}
    for c in old.get("conditions", []):
        try:
            cond = condition_from_id(c["id"])
        except (ConfigError, KeyError):  # a perturbation that no longer exists
            continue
        if cond not in conds:
            conds.append(cond)
    return sorted(conds, key=_order)


CSV_FIELDS = ("arm", "condition", "kind", "scenario", "perturbation", "level", "metric", "seeds", "episodes",
              "iqm", "iqm_ci95_low", "iqm_ci95_high", "mean", "mean_ci95_low", "mean_ci95_high",
              "drop_iqm", "drop_ci95_low", "drop_ci95_high", "relative_drop")


def _csv(rows: Sequence[Mapping[str, Any]]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(CSV_FIELDS), extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("n/a" if isinstance(v, float) and not math.isfinite(v) else v) for k, v in r.items()})
    return buf.getvalue()


def _kind(c: Condition) -> str:
    if c.id == IN_DISTRIBUTION:
        return "in_distribution"
    if c.scenario and not c.perturbations:
        return "scenario"
    if not c.scenario and len(c.perturbations) == 1:
        return P.get_perturbation(c.perturbations[0][0]).kind
    return "combined"


def _finite(x: Any) -> bool:
    return x is not None and isinstance(x, int | float) and math.isfinite(x)


def _lo(ci: tuple[float, float] | None) -> float:
    return math.nan if ci is None else float(ci[0])


def _hi(ci: tuple[float, float] | None) -> float:
    return math.nan if ci is None else float(ci[1])


def _clean(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def read_matrix(study: str | os.PathLike) -> dict[str, Any] | None:
    """``STUDY/robustness/matrix.json``, or ``None`` when the study has none."""
    rec = read_json(Path(study).expanduser() / ROBUSTNESS_DIR / "matrix.json")
    return rec if isinstance(rec, dict) and rec.get("rows") else None
