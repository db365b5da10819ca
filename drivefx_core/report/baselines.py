"""The report's baseline rows and each arm's improvement over its untrained network.

Baselines (:mod:`drivefx_core.baselines`) get the arms' statistics (mean, median, IQM
with stratified-bootstrap 95% CIs over per-seed scores, :func:`stats.aggregate`):
``untrained <arm>`` from each trial's ``evaluation_untrained.json``, ``random steering``
and ``lane keeper`` from the study's ``baselines.json`` (written by ``drivefx compare``). Nothing
here plays an episode or needs a model: a study without ``baselines.json`` is said to lack it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from drivefx_core.baselines import (
    BASELINES_FILE,
    LABELS,
    SCRIPTED,
    UNTRAINED_FILE,
    episode_mean,
    paired_improvement,
    read_baselines,
)
from drivefx_core.provenance import read_json
from drivefx_core.report.data import StudyData
from drivefx_core.report.stats import METRICS, aggregate, per_seed_scores


def baselines_command(study: StudyData) -> str:
    """The command that records the scripted baselines: the study's own compare, rerun (it skips
    the finished trials and plays the baselines at its end)."""
    import shlex

    from drivefx_core.study.record import last_compare_command

    if command := last_compare_command(study.record):
        return f"rerunning the study's compare (`{command}`)"
    return f"rerunning its `drivefx compare ... --out {shlex.quote(str(study.path))}`"


def untrained_scores(study: StudyData) -> dict[str, dict[str, dict[int, float]]]:
    """arm label -> metric -> {seed: mean over the untrained evaluation's episodes}."""
    out: dict[str, dict[str, dict[int, float]]] = {}
    for arm in study.arms:
        per: dict[str, dict[int, float]] = {m: {} for m in METRICS}
        for t in arm.trials:
            ev = read_json(t.folder / UNTRAINED_FILE)
            if isinstance(ev, dict) and ev.get("per_episode"):
                for metric, (key, _) in METRICS.items():
                    per[metric][t.seed] = episode_mean(ev, key)
        out[arm.label] = per
    return out


def baseline_section(study: StudyData, reps: int, seed: int = 0,
                     log: Callable[[str], None] | None = None) -> tuple[dict[str, Any], list[str]]:
    """``report.json``'s ``baselines`` dict (rows, improvement over untrained) and warnings."""
    warnings: list[str] = []
    if not (study.path / BASELINES_FILE).is_file():  # recorded by compare, never computed here
        warnings.append(f"No random or lane-keeper baseline: not recorded (no {BASELINES_FILE}); "
                        f"{baselines_command(study)} plays them and records them.")
    rows: list[dict[str, Any]] = []  # label, kind, source, metric -> ArmStats dict
    untrained = untrained_scores(study)
    for arm in study.arms:
        if any(untrained[arm.label].values()):
            rows.append({"label": f"untrained {arm.label}", "baseline": "untrained", "arm": arm.label,
                         "scores": untrained[arm.label]})
    scripted = read_baselines(study.path)
    for name in SCRIPTED:
        runs = scripted.get(name, {})
        errors = {ev["error"] for ev in runs.values() if "error" in ev}
        if errors:
            warnings.append(f"No {LABELS[name]} baseline: {'; '.join(sorted(errors))}")
        per = {m: {s: episode_mean(ev, key) for s, ev in runs.items() if ev.get("per_episode")}
               for m, (key, _) in METRICS.items()}
        if any(per.values()):
            rows.append({"label": LABELS[name], "baseline": name, "scores": per})
    out_rows = []
    for r in rows:
        stats = {m: aggregate({r["label"]: r["scores"][m]}, reps, seed)[r["label"]].to_dict() for m in METRICS}
        out_rows.append({k: v for k, v in r.items() if k != "scores"} | {"metrics": stats})
    improvement = {}
    for arm in study.arms:
        trained = per_seed_scores(arm)
        improvement[arm.label] = {
            m: paired_improvement(trained[m], untrained[arm.label][m], reps, seed) for m in METRICS
        }
    if study.arms and not any(any(v.values()) for v in untrained.values()):
        warnings.append(f"No untrained baseline: no trial has {UNTRAINED_FILE} (trained before drivefx "
                        "recorded it; rerun the study in a new folder to get it).")
    return {"rows": out_rows, "improvement_over_untrained": improvement}, warnings


__all__ = ["baseline_section", "untrained_scores"]
