"""Run a trial: :func:`run_trial`, and what it does with the folder it finds.

A finished, intact trial is skipped (its small damaged files rewritten from what is
intact, and said so); a finished trial with a damaged file is repaired, re-evaluated
or retrained, as :func:`drivefx_core.trialfolder.check_trial` plans; any other
trial is run by an attempt (:class:`~drivefx_core.trial.attempt._TrialRun`), which
resumes from the newest checkpoint.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from drivefx_core.config import Config
from drivefx_core.evaluation import Evaluation
from drivefx_core.interrupt import stop_on_signals
from drivefx_core.provenance import read_csv
from drivefx_core.trial.attempt import _TrialRun
from drivefx_core.trial.csvlogs import CURVE_FIELDS, write_csv
from drivefx_core.trial.folder_check import check_trial_folder
from drivefx_core.trial.results import TrialResult, read_result
from drivefx_core.trial.spec import TrialSpec
from drivefx_core.trialfolder import (
    CONFIG_FILE,
    EVAL_CURVE_FILE,
    EVALUATION_FILE,
    MODEL_FILE,
    STATUS_FILE,
    TrialFolder,
    check_trial,
    move_aside,
    rebuilt_status,
)


def run_trial(spec: TrialSpec | Mapping[str, Any]) -> TrialResult:
    """Train, evaluate and record one trial in ``spec.out``; skip it if already done.

    Self-contained: takes plain data (a :class:`TrialSpec` or its ``to_dict()``),
    imports what it needs, and writes the whole trial folder (see the module doc).
    A failure inside the trial is recorded (``status.json`` ``failed``, ``error.txt``)
    and returned as ``state="failed"``; a settings clash raises ``ConfigError``.
    Ctrl-C, SIGTERM and SIGHUP mark it ``interrupted`` (with a checkpoint at the last
    finished update) and propagate as ``KeyboardInterrupt``.
    """
    if not isinstance(spec, TrialSpec):
        spec = TrialSpec.from_dict(spec)
    check_trial_folder(spec)
    out = Path(spec.out)
    check = check_trial(out)
    config_note = _repair_config(spec) if check.was_done else None
    if check.done:
        res = read_result(out, spec.label, spec.extractor, spec.seed)
        notes = [n for n in (config_note, _repair_curve(out, check.evaluation)) if n]
        res.skipped, res.note = True, "; ".join(notes) or None
        return res
    run = _TrialRun(spec)
    if check.damaged:
        # a finished trial with a damaged file: repair it from what is intact, and say so
        what = check.describe()
        if check.plan == "rebuild-status":
            move_aside(out, STATUS_FILE)
            TrialFolder(out).write_status(rebuilt_status(check, spec.fingerprint,
                                                         Config.from_dict(spec.config).train.steps))
            res = read_result(out, spec.label, spec.extractor, spec.seed)
            res.skipped = True
            res.note = f"repaired: {what}; rebuilt it from evaluation.json (nothing retrained)"
            return res
        if check.plan == "re-evaluate":
            move_aside(out, EVALUATION_FILE)
            run = _TrialRun(spec, reevaluate=True, note=f"re-evaluated from model.zip ({what})")
        else:
            for name in (MODEL_FILE, EVALUATION_FILE):
                move_aside(out, name)
            run = _TrialRun(spec, note=f"retrained ({what})")
    with stop_on_signals():  # SIGTERM/SIGHUP stop it like Ctrl-C (drivefx_core.interrupt)
        return run.run()


def _repair_curve(out: Path, record: Mapping[str, Any] | None) -> str | None:
    """A finished trial's ``eval_curve.csv`` without its final row: rewrite that row from
    ``evaluation.json`` and keep the readable periodic rows (the damaged file is kept)."""
    fields, rows = read_csv(out / EVAL_CURVE_FILE)
    if record is None or (fields == CURVE_FIELDS and any(r.get("kind") == "final" for r in rows)):
        return None
    kept = [r for r in rows if fields == CURVE_FIELDS and r.get("kind") == "periodic"]
    why = "missing" if not (out / EVAL_CURVE_FILE).exists() else "damaged"
    move_aside(out, EVAL_CURVE_FILE)
    ev = Evaluation.from_dict(record)
    final = {"timesteps": int(record.get("timesteps") or 0), "kind": "final", **ev.aggregates(),
             "train_seconds": record.get("train_seconds", "")}
    write_csv(out / EVAL_CURVE_FILE, CURVE_FIELDS, [*kept, final])
    return (f"repaired: {EVAL_CURVE_FILE} was {why}; rewrote its final row from evaluation.json "
            f"({len(kept)} periodic row(s) kept)")


def _repair_config(spec: TrialSpec) -> str | None:
    """Write ``config.json`` again when it is damaged (check_trial_folder vouched for the spec)."""
    out = Path(spec.out)
    why = TrialFolder(out).config_problem(spec.fingerprint)
    if why is None:
        return None
    move_aside(out, CONFIG_FILE)
    _TrialRun(spec).write_static_files(command=False)
    return f"repaired: {CONFIG_FILE} was {why}; rewrote it from the requested settings (nothing retrained)"
