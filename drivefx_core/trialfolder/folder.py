"""``TrialFolder``: every read and write of one trial folder, and "open a finished trial".

A trial folder's files (:mod:`~drivefx_core.trialfolder.names`) are read and
written here only: the status and its transitions (``running``, ``done``,
``failed``, ``interrupted``), the config, the evaluations, the model and its
checksum, the checkpoints. :meth:`TrialFolder.open_finished` is the one check a
consumer of finished trials runs (``drivefx evaluate``, robustness, the report,
export): the same checksums ``compare`` checks, refused in one line that names
the file, the reason and the repair.
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from drivefx_core.errors import ConfigError
from drivefx_core.provenance import atomic_write_json, atomic_write_text, now_iso, read_json
from drivefx_core.trialfolder.checks import (
    TrialCheck,
    check_trial,
    read_json_file,
    sha256_file,
    usable_status,
)
from drivefx_core.trialfolder.names import (
    CHECKPOINT_DIR,
    CONFIG_FILE,
    DONE,
    ERROR_FILE,
    EVALUATION_FILE,
    FAILED,
    INTERRUPTED,
    MODEL_FILE,
    RUNNING,
    STATUS_FILE,
    UNTRAINED_FILE,
    VERSIONS_FILE,
)

#: what a rerun of compare does about each damaged file of a finished trial
_REPAIR = {
    STATUS_FILE: "rerun the train/compare command that made it: it rebuilds status.json (nothing retrained)",
    EVALUATION_FILE: "rerun the train/compare command that made it: it re-evaluates from model.zip",
    MODEL_FILE: "rerun the train/compare command that made it: it retrains the model from the trial's newest checkpoint "
                "(the damaged file is kept)",
    CONFIG_FILE: "rerun the train/compare command that made it: it rewrites config.json from the "
                 "requested settings (nothing retrained)",
}


class DamagedTrialError(ConfigError):
    """A finished trial whose files fail their checks (one line: file, reason, repair)."""


@dataclass
class FinishedTrial:
    """A trial folder that passed :meth:`TrialFolder.open_finished`: its verified records."""

    folder: TrialFolder
    meta: dict[str, Any]
    status: dict[str, Any]
    evaluation: dict[str, Any]
    has_model: bool


class TrialFolder:
    """One trial folder (``<study>/<arm>/seed_<k>``): its files, read and written here only."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)

    def __repr__(self) -> str:
        return f"TrialFolder({str(self.path)!r})"

    # -- paths ----------------------------------------------------------------
    def file(self, name: str) -> Path:
        """The path of the trial file ``name`` (one of :mod:`~drivefx_core.trialfolder.names`)."""
        return self.path / name

    @property
    def model_path(self) -> Path:
        return self.path / MODEL_FILE

    @property
    def checkpoint_dir(self) -> Path:
        return self.path / CHECKPOINT_DIR

    def has(self, name: str) -> bool:
        return (self.path / name).is_file()

    # -- reads ----------------------------------------------------------------
    def read_config(self) -> dict[str, Any] | None:
        """config.json, or ``None`` when it is missing or not a trial config."""
        meta = read_json(self.path / CONFIG_FILE)
        return meta if isinstance(meta, dict) and isinstance(meta.get("config"), dict) else None

    def read_status(self) -> dict[str, Any]:
        """status.json when it is usable, else ``{}`` (a damaged one starts afresh)."""
        return usable_status(read_json(self.path / STATUS_FILE))

    def read_evaluation(self) -> dict[str, Any] | None:
        value = read_json(self.path / EVALUATION_FILE)
        return value if isinstance(value, dict) else None

    def read_untrained(self) -> dict[str, Any] | None:
        value = read_json(self.path / UNTRAINED_FILE)
        return value if isinstance(value, dict) else None

    def torch_threads(self) -> int | None:
        """The torch intra-op thread count the trial trained and evaluated with: ``train.torch_threads``
        of its config when set (the trial sets it), else the count its ``versions.json`` recorded,
        else ``None`` (not recorded).

        A replay of its policy must use the same count to reproduce ``evaluation.json``: some
        CPU kernels (GroupNorm's, for one) reduce in an order that depends on it, and a trained
        policy's races amplify the last-bit difference (docs/reproducing-the-paper.md).
        """
        meta = self.read_config() or {}
        set_by_config = (meta.get("config", {}).get("train") or {}).get("torch_threads")
        if isinstance(set_by_config, int) and set_by_config > 0:
            return set_by_config
        recorded = (read_json(self.path / VERSIONS_FILE) or {}).get("torch_threads")
        return recorded if isinstance(recorded, int) and recorded > 0 else None

    def check(self, *, model: bool = True) -> TrialCheck:
        """The finished-state check of :func:`~drivefx_core.trialfolder.checks.check_trial`."""
        return check_trial(self.path, model=model)

    def config_problem(self, fingerprint: str | None = None) -> str | None:
        """Why config.json cannot be trusted, or ``None``: missing, unreadable, another
        fingerprint, or changed since the trial finished (status.json's checksum)."""
        meta, why = read_json_file(self.path / CONFIG_FILE)
        if why is not None:
            return why
        if not isinstance(meta, dict) or not isinstance(meta.get("config"), dict):
            return "not a trial config"
        if fingerprint is not None and meta.get("fingerprint") != fingerprint:
            return "for other settings (fingerprint differs)"
        expected = (self.read_status().get("checksums") or {}).get(CONFIG_FILE)
        if expected and sha256_file(self.path / CONFIG_FILE) != expected:
            return "changed since it was written (checksum differs)"
        return None

    def checksums(self) -> dict[str, str | None]:
        """The checksums a finished trial's status.json records (model, evaluation, config)."""
        return {name: sha256_file(self.path / name) for name in (MODEL_FILE, EVALUATION_FILE, CONFIG_FILE)}

    # -- writes ---------------------------------------------------------------
    def write_config(self, meta: dict[str, Any]) -> None:
        """Write config.json; a finished trial's recorded checksum follows (a repair)."""
        atomic_write_json(self.path / CONFIG_FILE, meta)
        status = self.read_status()
        sums = status.get("checksums")
        if status.get("state") == DONE and isinstance(sums, dict) and CONFIG_FILE in sums:
            self.write_status({**status, "checksums": {**sums, CONFIG_FILE: sha256_file(self.path / CONFIG_FILE)}})

    def write_status(self, status: dict[str, Any]) -> None:
        """Write status.json as given (the trial's own record, ``updated`` set by the caller)."""
        atomic_write_json(self.path / STATUS_FILE, status)

    def write_evaluation(self, record: dict[str, Any]) -> None:
        atomic_write_json(self.path / EVALUATION_FILE, record)

    def write_untrained(self, record: dict[str, Any]) -> None:
        atomic_write_json(self.path / UNTRAINED_FILE, record)

    def write_error(self, text: str) -> None:
        atomic_write_text(self.path / ERROR_FILE, text.rstrip() + "\n")

    # -- outcomes reported from outside the trial (executors) -----------------
    def record_failed(self, error: str, detail: str | None = None) -> bool:
        """A trial whose process or task died without a result: status ``failed`` and
        error.txt, when the folder is a started, unfinished trial. ``True`` if written."""
        if not self.has(CONFIG_FILE) or self.check(model=True).done:
            return False
        status = dict(self.read_status())
        status.update(state=FAILED, error=error, finished=now_iso(), updated=now_iso())
        with contextlib.suppress(OSError):
            self.write_status(status)
            self.write_error(detail or error)
            return True
        return False

    def record_interrupted(self, why: str) -> bool:
        """A ``running`` trial stopped from outside (a cancelled task): status ``interrupted``."""
        status = self.read_status()
        if status.get("state") != RUNNING:
            return False
        status = {**status, "state": INTERRUPTED, "finished": now_iso(), "updated": now_iso(),
                  "error": f"{why}; rerun the same command to resume"}
        with contextlib.suppress(OSError):
            self.write_status(status)
            return True
        return False

    # -- the one "open a finished trial" ----------------------------------------
    def open_finished(self, *, model: bool = True, export_of: str | None = None) -> FinishedTrial:
        """The verified records of a finished trial, or :class:`DamagedTrialError` (one line).

        ``model=True`` also requires an intact model.zip (its recorded SHA-256).
        ``export_of``: the source study when this trial is in an export (results only):
        the repair is named there, since a compare cannot run on an export.
        """
        where = str(self.path)
        meta = self.read_config()
        if meta is None:
            why = self.config_problem() or "not a trial config"
            raise DamagedTrialError(f"{where!r} has no usable {CONFIG_FILE} ({why}); it is not a drivefx "
                                    "trial folder, or rerun the compare that made it to rewrite it.")
        check = self.check(model=model)
        if not check.was_done:
            state = self.read_status().get("state") or "not started"
            raise DamagedTrialError(f"trial {where!r} is not finished (state {state}); rerun its "
                                    "train/compare command to resume it.")
        problems = dict(check.problems)
        if (why := self.config_problem()) is not None:
            problems[CONFIG_FILE] = why
        if problems:
            name, why = next(iter(problems.items()))
            raise DamagedTrialError(f"{str(self.path / name)!r} is {why}; {self._repair(name, export_of)}.")
        return FinishedTrial(self, meta, check.status or {}, check.evaluation or {}, self.has(MODEL_FILE))

    def _repair(self, name: str, export_of: str | None) -> str:
        if export_of is None:
            return _REPAIR[name]
        trial = self.path.parent.name + "/" + self.path.name
        return (f"this trial is in an export (results only), so repair it in the source study: rerun the "
                f"compare of {export_of!r} (trial {trial}), then export it again")


__all__ = ["DamagedTrialError", "FinishedTrial", "TrialFolder"]
