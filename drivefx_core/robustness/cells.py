"""The cells of the robustness matrix: one Evaluation per trial x condition, reused when valid.

``STUDY/robustness/cells/<arm>/seed_<k>/<condition>.json`` holds the condition's parameters,
the trial's fingerprint and the evaluation. A cell is reused when its trial fingerprint,
condition parameters and deterministic flag match and it holds every requested seed (a
subset is taken), so a rerun recomputes nothing. The in-distribution cell is the trial's
own ``evaluation.json`` when that covers the requested seeds. :func:`run_trial_cells` fills
one trial's missing cells (picklable :class:`TrialJob`: it runs in a worker process).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from drivefx_core.provenance import (
    atomic_write_json,
    now_iso,
    read_json,
)
from drivefx_core.robustness.conditions import (
    IN_DISTRIBUTION,
    Condition,
    TrialRun,
    evaluate_trial,
    load_model,
    load_trial,
)
from drivefx_core.trialfolder import EVALUATION_FILE, TrialFolder

CELL_FORMAT = 1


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

                # the trial's own thread count where it recorded one: GroupNorm's CPU kernel, for
                # one, rounds with another count otherwise, and a trained policy's races
                # amplify that (an in-distribution cell evaluated anew would not be
                # evaluation.json's); the job's share of the cores otherwise
                torch.set_num_threads(TrialFolder(job.run).torch_threads() or max(1, int(job.torch_threads)))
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
