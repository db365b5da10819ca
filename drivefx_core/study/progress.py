"""Where a study folder stands: which trials are done, running, interrupted, failed or still to run.

Read-only: it writes nothing and holds no lock (it only asks whether one is held), so it is
safe beside the ``drivefx compare`` that runs the study (``drivefx status STUDY``). Each
trial's state comes from its folder's records (:class:`~drivefx_core.trialfolder.TrialFolder`);
whether it still runs comes from the study's lock, judged as a rerun of ``compare`` judges
it: a trial recorded as running in a study that no process runs was interrupted, and the
next ``compare`` resumes it from its last checkpoint.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import statistics
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from drivefx_core.errors import ConfigError
from drivefx_core.provenance import read_csv, read_json
from drivefx_core.study.folders import LOCK_FILE, STUDY_FILE, is_export
from drivefx_core.study.record import last_compare_command
from drivefx_core.study.resume import lock_holder
from drivefx_core.trial import checkpoints
from drivefx_core.trialfolder import (
    DONE,
    EVALUATION_FILE,
    FAILED,
    INTERRUPTED,
    PROGRESS_FILE,
    RUNNING,
    STATUS_FILE,
    TRAIN_SECONDS_KEY,
    TrialFolder,
)

#: states of :class:`TrialProgress` beyond status.json's own
TO_RUN, DAMAGED = "to run", "damaged"


@dataclass(frozen=True)
class TrialProgress:
    """One planned trial of a study, as its folder records it now."""

    label: str
    seed: int
    folder: str
    #: done, running, interrupted, failed, to run, damaged
    state: str
    target_steps: int | None = None
    #: steps trained so far (the live count from progress.csv while it runs)
    timesteps: int | None = None
    #: the last checkpoint's step: where a rerun resumes an unfinished trial
    checkpoint: int | None = None
    attempts: int | None = None
    train_seconds: float | None = None
    #: a done trial's mean survival over its evaluation races
    mean_survival_s: float | None = None
    #: a running trial's seconds to its target at this sitting's pace (None: not yet measurable)
    eta_seconds: float | None = None
    error: str | None = None


@dataclass(frozen=True)
class StudyProgress:
    """A study folder's trials and who runs it."""

    path: str
    trials: list[TrialProgress]
    #: the pid of the drivefx process running the study now (None: nobody runs it)
    runner_pid: int | None
    #: the last compare that ran it: rerun it to go on (None: the record holds none)
    command: str | None = None

    def count(self, state: str) -> int:
        return sum(t.state == state for t in self.trials)

    def remaining_seconds(self) -> float | None:
        """Training seconds the unfinished trials still need, one after another: a running trial's
        ETA, and for the others the median training time of their arm's finished trials, less
        what their checkpoint holds (None: an unfinished trial's arm has no finished trial yet).
        Trials that run side by side share the time; on a shared machine it is a rough guide."""
        pace: dict[str, list[float]] = {}
        for t in self.trials:
            if t.state == DONE and t.train_seconds:
                pace.setdefault(t.label, []).append(t.train_seconds)
        total = 0.0
        for t in self.trials:
            if t.state == DONE:
                continue
            if t.state == RUNNING and t.eta_seconds is not None:
                total += t.eta_seconds
            elif t.label in pace:
                left = 1 - (t.checkpoint or 0) / t.target_steps if t.target_steps else 1
                total += statistics.median(pace[t.label]) * max(0.0, left)
            else:
                return None
        return total

    def to_json(self) -> dict[str, Any]:
        return {"study": self.path, "runner_pid": self.runner_pid, "command": self.command,
                "remaining_seconds": self.remaining_seconds(),
                "counts": {s: self.count(s) for s in (DONE, RUNNING, INTERRUPTED, FAILED, TO_RUN, DAMAGED)},
                "trials": [asdict(t) for t in self.trials]}


def _last_checkpoint(folder: TrialFolder) -> int | None:
    newest = checkpoints(folder.path)
    return newest[0][0] if newest else None


def _live_steps(folder: TrialFolder) -> tuple[int | None, float | None, float | None]:
    """The steps and training seconds in progress.csv's last complete row (the seconds: None for a
    trial from before drivefx logged them), and when that file was last written."""
    path = folder.file(PROGRESS_FILE)
    try:
        _, rows = read_csv(path)
        mtime = path.stat().st_mtime
    except (OSError, ValueError):
        return None, None, None
    for row in reversed(rows):
        try:
            steps = int(float(row["time/total_timesteps"]))
        except (KeyError, TypeError, ValueError):
            continue
        try:
            seconds = float(row[TRAIN_SECONDS_KEY])
        except (KeyError, TypeError, ValueError):
            seconds = None
        return steps, seconds, mtime
    return None, None, mtime


def _seconds_since(iso: Any, until: float) -> float | None:
    try:
        return until - dt.datetime.fromisoformat(str(iso)).timestamp()
    except ValueError:
        return None


def _eta(status: Mapping[str, Any], steps: int | None, written: float | None) -> float | None:
    """Seconds to the target at the pace of this sitting: steps since it resumed over the time taken."""
    start, target = status.get("resumed_from") or 0, status.get("target_steps")
    if steps is None or written is None or not target or steps <= start:
        return None
    elapsed = _seconds_since(status.get("started"), written)
    if not elapsed or elapsed <= 0:
        return None
    return max(0.0, (target - steps) * elapsed / (steps - start))


#: clock skew allowed between the host that locked the study and one that runs its trial (Ray)
CLOCK_SKEW_S = 60.0


def _started_by(status: Mapping[str, Any], since: float | None) -> bool:
    """The trial (re)started after the study's current run took its lock: that run runs it. A
    status.json still saying running from before is a trial the run has not reached again."""
    if since is None:
        return True
    started = _seconds_since(status.get("started"), since)  # lock time - trial start, in seconds
    return started is None or started <= CLOCK_SKEW_S


def _trial(study: Path, rec: Mapping[str, Any], runner: int | None, since: float | None = None) -> TrialProgress:
    folder = TrialFolder(study / rec["folder"])
    base = {"label": rec.get("label") or rec.get("extractor"), "seed": rec.get("seed"), "folder": rec["folder"]}
    if not folder.path.is_dir():
        return TrialProgress(**base, state=TO_RUN)
    status = folder.read_status()
    checkpoint = _last_checkpoint(folder)
    common = dict(target_steps=status.get("target_steps"), attempts=status.get("attempts"),
                  checkpoint=checkpoint, train_seconds=status.get("train_seconds"))
    state = status.get("state")
    if state == DONE:
        evaluation = folder.read_evaluation()
        if evaluation is None:
            return TrialProgress(**base, state=DAMAGED, **common, error=f"done, but {EVALUATION_FILE} is unreadable")
        return TrialProgress(**base, state=DONE, timesteps=status.get("timesteps"), **common,
                             mean_survival_s=evaluation.get("mean_survival_s"))
    if state == FAILED:
        return TrialProgress(**base, state=FAILED, timesteps=status.get("timesteps"), **common,
                             error=status.get("error"))
    if state == RUNNING and runner is not None and _started_by(status, since):
        steps, seconds, written = _live_steps(folder)
        steps = max(s for s in (steps, status.get("timesteps"), 0) if s is not None)
        if seconds is not None:  # live: its training time at its last logged rollout
            common["train_seconds"] = seconds
        return TrialProgress(**base, state=RUNNING, timesteps=steps, **common, eta_seconds=_eta(status, steps, written))
    if state in (RUNNING, INTERRUPTED):  # recorded as running, but nobody runs the study: interrupted
        return TrialProgress(**base, state=INTERRUPTED, timesteps=checkpoint or 0, **common)
    # created (config.json) but never started, or a status.json that no longer reads
    return TrialProgress(**base, state=TO_RUN if not status else DAMAGED, **common)


def study_progress(study: str | Path) -> StudyProgress:
    """Every planned trial of the study folder ``study`` and its state (reads files only)."""
    path = Path(study)
    rec = read_json(path / STUDY_FILE)
    if not isinstance(rec, dict) or not isinstance(rec.get("trials"), list):
        if TrialFolder(path).read_config() is not None:
            raise ConfigError(f"{str(path)!r} is a trial folder (drivefx train), not a study; its state is "
                              f"in its {STATUS_FILE}, and `drivefx train` with the same arguments resumes it.")
        raise ConfigError(f"{str(path)!r} is not a study folder (no readable {STUDY_FILE}); pass the --out "
                          "folder of a drivefx compare.")
    runner = None if is_export(path) else lock_holder(path / LOCK_FILE)
    lock = read_json(path / LOCK_FILE) if runner is not None else None
    since = None
    if isinstance(lock, dict):
        with contextlib.suppress(TypeError, ValueError):
            since = dt.datetime.fromisoformat(str(lock.get("since"))).timestamp()
    trials = [_trial(path, t, runner, since) for t in rec["trials"] if isinstance(t, dict) and t.get("folder")]
    return StudyProgress(path=str(path), trials=trials, runner_pid=runner, command=last_compare_command(rec))


__all__ = ["DAMAGED", "TO_RUN", "StudyProgress", "TrialProgress", "study_progress"]
