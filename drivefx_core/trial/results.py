"""What a trial folder says: :class:`TrialResult`, read back from the files, and its checkpoints.

The summary, the executors and :func:`~drivefx_core.trial.run.run_trial` read a
trial's outcome here; the checks behind it (checksums, what is damaged) are
:mod:`drivefx_core.trialfolder`'s.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from drivefx_core.evaluation import Evaluation
from drivefx_core.provenance import read_json
from drivefx_core.trial.spec import TrialSpec
from drivefx_core.trialfolder import CHECKPOINT_DIR, CONFIG_FILE, check_trial

_CKPT_RE = re.compile(r"^step_(\d+)\.zip$")


@dataclass
class TrialResult:
    """What :func:`~drivefx_core.trial.run.run_trial` returns (also readable back from a
    folder: :func:`read_result`)."""

    label: str
    extractor: str
    seed: int
    out: str
    state: str  # done | failed | interrupted | running (a folder whose trial never finished)
    skipped: bool = False  # was already done: nothing trained
    resumed_from: int | None = None
    timesteps: int | None = None
    train_seconds: float | None = None
    evaluation: dict[str, Any] | None = field(default=None)  # Evaluation aggregates
    error: str | None = None
    note: str | None = None  # what this run did besides training: re-evaluated, repaired

    @property
    def done(self) -> bool:
        return self.state == "done"


def is_done(folder: str | os.PathLike) -> bool:
    """A finished, verified trial: ``status.json`` says done, ``evaluation.json`` is
    readable and ``model.zip`` is intact (checksums; :mod:`drivefx_core.trialfolder.checks`)."""
    return check_trial(folder).done


def finished_result(spec: TrialSpec) -> TrialResult | None:
    """The recorded result of a trial that is already done (``skipped``), else ``None``.

    What :func:`~drivefx_core.trial.run.run_trial` returns for a finished trial, without
    starting anything: executors ask before they start a process or a Ray task for a trial.
    """
    if not is_done(spec.out):
        return None
    res = read_result(spec.out, spec.label, spec.extractor, spec.seed)
    res.skipped = True
    return res


def read_result(folder: str | os.PathLike, label: str = "", extractor: str = "", seed: int = -1,
                *, model: bool = True) -> TrialResult:
    """The result recorded in a trial folder (``state`` ``missing`` if it has none,
    ``damaged`` if it finished once and a file of it is damaged now).

    ``model=False``: done on its evaluation alone, ``model.zip`` unchecked (an exported study).
    """
    folder = Path(folder)
    check = check_trial(folder, model=model)
    status = check.status or {}
    cfg = read_json(folder / CONFIG_FILE)
    cfg = cfg if isinstance(cfg, dict) else {}
    agg = Evaluation.from_dict(check.evaluation).aggregates() if check.done else None
    state = status.get("state", "missing") if status else "missing"
    error = status.get("error")
    if check.damaged:
        state, error = "damaged", f"{check.describe()}; rerun the same command to {check.plan_text()}"
    ev = check.evaluation or {}
    return TrialResult(
        label=cfg.get("label", ev.get("label", label)),
        extractor=cfg.get("extractor", ev.get("extractor", extractor)),
        seed=cfg.get("seed", ev.get("seed", seed)),
        out=str(folder),
        state=state,
        resumed_from=status.get("resumed_from"),
        timesteps=status.get("timesteps"),
        train_seconds=status.get("train_seconds", ev.get("train_seconds")),
        evaluation=agg,
        error=error,
        note=status.get("note"),
    )


def checkpoints(folder: str | os.PathLike) -> list[tuple[int, Path]]:
    """``(timesteps, path)`` of the trial's checkpoints, newest first."""
    d = Path(folder) / CHECKPOINT_DIR
    if not d.is_dir():
        return []
    out = []
    for p in d.iterdir():
        m = _CKPT_RE.match(p.name)
        if m:
            out.append((int(m.group(1)), p))
    return sorted(out, reverse=True)
