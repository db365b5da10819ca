"""Running the robustness matrix: every missing cell, here or in a process pool, then the matrix.

:func:`run_robustness` fills the cells of a :class:`~drivefx_core.robustness.plan.RobustnessPlan`
(``jobs`` spawned worker processes, one trial each; a stop signal ends the workers at once,
:func:`_stop_pool`), writes the matrix (:mod:`~drivefx_core.robustness.aggregate`) and the
example frames of every perturbation.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import drivefx_core.robustness.perturbations as P
from drivefx_core.errors import first_line
from drivefx_core.provenance import (
    atomic_write_json,
    fingerprint,
    now_iso,
    read_json,
)
from drivefx_core.robustness.aggregate import write_matrix
from drivefx_core.robustness.cells import TrialJob, run_trial_cells
from drivefx_core.robustness.conditions import (
    TrialRun,
)
from drivefx_core.robustness.plan import RobustnessPlan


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
