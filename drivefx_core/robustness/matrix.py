"""``drivefx robustness STUDY``: every arm x condition, from per-seed scores, resumable.

Conditions: in-distribution (the trial's scenario, unperturbed), every other
scenario with the same action space, and every perturbation at levels 1-3 on the
trial's scenario (``--quick``: level 2 only). Each finished trial is evaluated
under each condition on its own fixed evaluation seeds (``--episodes N``: the
first N of them) with its deterministic flag.

Folder ``STUDY/robustness/``::

    cells/<arm>/seed_<k>/<condition>.json   one Evaluation per trial x condition, with the
                                            condition's parameters and the trial's fingerprint
    matrix.json, matrix.csv                 per arm x condition: IQM (and mean) over seeds with
                                            95% stratified-bootstrap CIs, drop vs in-distribution
    perturbations.png                       one example frame per perturbation and level

A cell is reused when its trial fingerprint, condition parameters and
deterministic flag match and it holds every requested seed (a subset is taken),
so a rerun recomputes nothing. The in-distribution cell is the trial's own
``evaluation.json`` when that covers the requested seeds.
"""

from __future__ import annotations

import contextlib
import csv
import io
import math
import os
import statistics
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import drivefx_core.robustness.perturbations as P
from drivefx_core.errors import ConfigError, first_line
from drivefx_core.numbers import check_positive_int
from drivefx_core.provenance import (
    atomic_write_json,
    atomic_write_text,
    fingerprint,
    now_iso,
    read_json,
)
from drivefx_core.report.data import load_study
from drivefx_core.robustness.conditions import (
    IN_DISTRIBUTION,
    Condition,
    TrialRun,
    check_action_space,
    check_condition,
    compatible_scenarios,
    evaluate_trial,
    load_model,
    load_trial,
    parse_condition,
)
from drivefx_core.scenarios import get_scenario, list_scenarios
from drivefx_core.study import export_source, is_export
from drivefx_core.trialfolder import EVALUATION_FILE, TrialFolder

ROBUSTNESS_DIR = "robustness"
CELL_FORMAT = 1
MATRIX_FORMAT = 1
METRICS = {"survival_s": "survival_s", "return": "episode_return"}
QUICK_LEVELS = (2,)


@dataclass
class RobustnessPlan:
    """What a run will evaluate: trials, conditions, seeds per trial."""

    study: Path
    trials: list[dict[str, Any]]  # label, arm folder, seed, TrialRun
    conditions: list[Condition]
    episodes: int | None
    notices: list[str] = field(default_factory=list)

    @property
    def out(self) -> Path:
        return self.study / ROBUSTNESS_DIR

    @property
    def n_cells(self) -> int:
        return len(self.trials) * len(self.conditions)


def default_conditions(scenario: str, levels: Sequence[int] = (1, 2, 3),
                       perturb: Sequence[str] = (), scenarios: Sequence[str] | None = None,
                       ) -> tuple[list[Condition], list[str]]:
    """In-distribution, compatible scenarios and perturbation x level (filtered); and notices.

    ``perturb``: names (all their ``levels``) or ``name=level``; ``scenarios``: target
    names. With either filter, only the conditions it names (plus in-distribution).
    """
    notices: list[str] = []
    out = [Condition()]
    filtered = bool(perturb) or scenarios is not None
    wanted_sc = compatible_scenarios(scenario) if not filtered else []
    for s in scenarios or []:
        name = get_scenario(s).name
        check_condition_static(scenario, name)
        if name != scenario and name not in wanted_sc:
            wanted_sc.append(name)
    out += [Condition(s) for s in wanted_sc]
    items: list[tuple[str, int]] = []
    if not filtered:
        items = [(n, lv) for n in P.PERTURBATIONS for lv in levels]
    for text in perturb:
        if "=" in str(text):
            items.append(P.parse_perturb(text))
        else:
            P.get_perturbation(str(text))
            items += [(str(text), lv) for lv in levels]
    for name, lv in items:
        p = P.get_perturbation(name)
        if p.scenarios is not None and scenario not in p.scenarios:
            note = f"{name} is defined for {', '.join(p.scenarios)} only: skipped on {scenario}."
            if note not in notices:
                notices.append(note)
            continue
        c = Condition(None, ((name, lv),))
        if c not in out:
            out.append(c)
    return out, notices


def check_condition_static(trial_scenario: str, target: str) -> None:
    """An incompatible target scenario is refused before anything loads."""
    check_action_space(trial_scenario, target, "the study was", "its policies")


def plan_robustness(
    study: str | os.PathLike,
    *,
    episodes: int | None = None,
    perturb: Sequence[str] = (),
    scenarios: Sequence[str] | None = None,
    quick: bool = False,
) -> RobustnessPlan:
    """Validate the study and the filters and list trials x conditions; nothing runs."""
    check_positive_int(episodes, "--episodes", none=True)
    data = load_study(study)
    trials = []
    skipped: list[str] = []
    for arm in data.arms:
        for t in arm.trials:
            if is_export(data.path):
                continue  # results only: refused below, naming the source
            if not (t.done or t.state == "incomplete"):
                skipped.append(f"{arm.label} seed {t.seed} skipped: {t.reason}")
            else:
                try:  # the checks compare runs, the model's checksum included (DM19, DM21)
                    trials.append({"label": arm.label, "folder": arm.folder, "seed": t.seed,
                                   "trial": load_trial(t.folder)})
                except ConfigError as exc:  # named, and the other trials still run (DM20)
                    skipped.append(f"{arm.label} seed {t.seed} skipped: {exc}")
    if not trials and is_export(data.path):
        raise ConfigError(
            f"study {str(data.path)!r} is an export (results only, no models); run the robustness "
            f"matrix on {export_source(data.path)!r}, then export it again."
        )
    if not trials:
        why = f" ({skipped[0]})" if skipped else ""
        raise ConfigError(
            f"study {str(data.path)!r} has no finished trial with an intact model.zip{why}; run its compare first."
        )
    scenario = trials[0]["trial"].scenario
    levels = QUICK_LEVELS if quick else (1, 2, 3)
    conditions, notices = default_conditions(scenario, levels, perturb, scenarios)
    for t in trials:
        for c in conditions:
            check_condition(t["trial"], c)
    n_eval = trials[0]["trial"].config.eval.episodes
    if episodes is not None and episodes > n_eval:
        raise ConfigError(
            f"--episodes {episodes} is more than the trials' {n_eval} evaluation episodes; pass at most {n_eval}."
        )
    return RobustnessPlan(data.path, trials, conditions, episodes, skipped + notices)


# -- cells ----------------------------------------------------------------------------------


def cell_path(out: Path, folder: str, seed: int, condition: Condition) -> Path:
    return out / "cells" / folder / f"seed_{seed}" / condition.file_name


def _cell_key(trial: TrialRun, condition: Condition) -> dict[str, Any]:
    return {"condition": condition.id, "parameters": condition.parameters(trial.scenario),
            "trial_fingerprint": trial.fingerprint, "deterministic": trial.config.eval.deterministic}


def _subset(ev: Mapping[str, Any], seeds: Sequence[int]) -> list[dict[str, Any]] | None:
    by_seed = {int(e["seed"]): e for e in ev.get("per_episode") or []}
    if not all(int(s) in by_seed for s in seeds):
        return None
    return [by_seed[int(s)] for s in seeds]


def cached_cell(path: Path, trial: TrialRun, condition: Condition, seeds: Sequence[int]) -> list[dict] | None:
    """The stored episodes of ``seeds`` if ``path`` is a matching cell, else ``None``."""
    rec = read_json(path)
    if not isinstance(rec, dict) or rec.get("format") != CELL_FORMAT:
        return None
    import json

    key = _cell_key(trial, condition)
    # compare through JSON: tuples in parameters are lists once stored
    if json.loads(json.dumps(rec.get("key"), default=str)) != json.loads(json.dumps(key, default=str)):
        return None
    return _subset(rec.get("evaluation") or {}, seeds)


def _from_trial_evaluation(trial: TrialRun, seeds: Sequence[int]) -> list[dict] | None:
    ev = TrialFolder(trial.folder).read_evaluation()
    if not isinstance(ev, dict) or ev.get("deterministic", True) != trial.config.eval.deterministic:
        return None
    return _subset(ev, seeds)


@dataclass
class TrialJob:
    """One trial's cells to fill (picklable: runs in a worker process with ``--jobs``)."""

    out: Path
    folder: str
    seed: int
    run: Path
    conditions: list[Condition]
    episodes: int | None
    torch_threads: int = 1


def run_trial_cells(job: TrialJob, log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Fill the missing cells of one trial; returns counts and seconds per computed cell."""
    say = log or (lambda _m: None)
    trial = load_trial(job.run)
    seeds = trial.eval_seeds(job.episodes)
    done = {"computed": 0, "cached": 0, "seconds": [], "steps": 0}
    envs: dict[str, Any] = {}  # base envs shared by the conditions that only wrap observations
    try:
        _fill(job, trial, seeds, envs, done, say)
    finally:
        for env in envs.values():
            env.close()
    return done


def _fill(job: TrialJob, trial: TrialRun, seeds: list[int], envs: dict[str, Any], done: dict[str, Any],
          say: Callable[[str], None]) -> None:
    model = None
    for c in job.conditions:
        path = cell_path(job.out, job.folder, job.seed, c)
        if cached_cell(path, trial, c, seeds) is not None:
            done["cached"] += 1
            continue
        source = "evaluated"
        episodes = _from_trial_evaluation(trial, seeds) if c.id == IN_DISTRIBUTION else None
        t0 = time.perf_counter()
        if episodes is not None:
            source = EVALUATION_FILE
            ev_dict = {"scenario": trial.scenario, "seeds": list(seeds), "per_episode": episodes}
        else:
            if model is None:
                import torch

                torch.set_num_threads(max(1, int(job.torch_threads)))
                model = load_model(trial)
            ev = evaluate_trial(trial, c, seeds, model, envs)
            ev_dict = ev.to_dict()
            done["steps"] += sum(e.steps for e in ev.episodes)
        seconds = time.perf_counter() - t0
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_json(path, {"format": CELL_FORMAT, "created": now_iso(), "key": _cell_key(trial, c),
                                 "source": source, "seconds": round(seconds, 3), "evaluation": ev_dict})
        done["computed"] += 1
        if source == "evaluated":
            done["seconds"].append(seconds)
        say(f"{job.folder} seed {job.seed}: {c.id} ({source}, {seconds:.1f} s)")


def run_robustness(
    plan: RobustnessPlan,
    *,
    jobs: int = 1,
    reps: int | None = None,
    examples: bool = True,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Fill every missing cell (``jobs`` worker processes, one trial each), then write the matrix."""
    say = log or (lambda _m: None)
    plan.out.mkdir(parents=True, exist_ok=True)
    job_list = [TrialJob(plan.out, t["folder"], t["seed"], t["trial"].folder, plan.conditions, plan.episodes)
                for t in plan.trials]
    t0 = time.perf_counter()
    if jobs > 1 and len(job_list) > 1:
        import multiprocessing

        pool = ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn"))
        try:
            results = list(pool.map(run_trial_cells, job_list))
        except BaseException:
            _stop_pool(pool)  # a stop signal, Ctrl-C or an error: not the queued trials' cells first
            raise
        pool.shutdown()
        for j, r in zip(job_list, results, strict=True):
            say(f"{j.folder} seed {j.seed}: {r['computed']} computed, {r['cached']} cached")
    else:
        results = [run_trial_cells(j, say) for j in job_list]
    counts = {
        "computed": sum(r["computed"] for r in results),
        "cached": sum(r["cached"] for r in results),
        "evaluated_seconds": round(sum(sum(r["seconds"]) for r in results), 3),
        "evaluated_cells": sum(len(r["seconds"]) for r in results),
        "evaluated_steps": sum(r["steps"] for r in results),
        "wall_seconds": round(time.perf_counter() - t0, 3),
    }
    matrix = write_matrix(plan, reps=reps, run=counts)
    if examples:
        try:
            _examples(plan)
        except Exception as exc:  # an example image never fails the matrix
            first = first_line(exc)
            say(f"no example image: {type(exc).__name__}: {first}")
    return matrix


def _stop_pool(pool: ProcessPoolExecutor) -> None:
    """Cancel the queued trials and end the running workers now.

    Leaving the pool's ``with`` block would wait for every queued trial: a SIGTERM to
    ``drivefx robustness --jobs N`` computed the whole matrix before it exited. Each cell
    is written whole (atomically) when it finishes, so ending a worker loses at most the
    cell it was computing; the rerun computes it and reuses the rest.
    """
    stop = getattr(pool, "terminate_workers", None)  # Python 3.14+
    if stop is not None:
        stop()
        return
    # before 3.14 there is no public way; shutdown() forgets the processes, so take them first
    workers = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in workers:
        with contextlib.suppress(OSError, ValueError):
            proc.terminate()
    for proc in workers:
        proc.join(timeout=10)


def _examples(plan: RobustnessPlan) -> None:
    """``perturbations.png`` for the study's settings, unless it is there for the same ones."""
    from drivefx_core.robustness.images import EXAMPLES_VERSION, write_examples

    trial: TrialRun = plan.trials[0]["trial"]
    env = trial.config.env
    key = fingerprint({"scenario": env.scenario, "config": env.config, "stack": env.stack_size,
                       "seeds": trial.eval_seeds()[:10], "table": P.table(), "version": EXAMPLES_VERSION})
    png, meta = plan.out / "perturbations.png", plan.out / "perturbations.json"
    if png.is_file() and (read_json(meta) or {}).get("key") == key:
        return
    write_examples(trial, png)
    atomic_write_json(meta, {"key": key, "created": now_iso()})


# -- the matrix -----------------------------------------------------------------------------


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


__all__ = [
    "ROBUSTNESS_DIR",
    "RobustnessPlan",
    "default_conditions",
    "plan_robustness",
    "read_matrix",
    "run_robustness",
    "run_trial_cells",
    "write_matrix",
]
