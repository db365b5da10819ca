"""Refuse a trial folder that holds something else: another trial's settings, a study, a file.

:func:`~drivefx_core.trial.run.run_trial` calls :func:`check_trial_folder` before it
writes anything, and planning calls it for every planned trial (``study/plan.py``,
``study/resume.py``), so a folder made with other settings is refused, never overwritten.
"""

from __future__ import annotations

from pathlib import Path

from drivefx_core.errors import ConfigError
from drivefx_core.provenance import read_json, refuse_other_settings
from drivefx_core.trial.spec import TrialSpec
from drivefx_core.trialfolder import (
    CHECKPOINT_DIR,
    CONFIG_FILE,
    EVALUATION_FILE,
    MODEL_FILE,
    STATUS_FILE,
)


def _check_parent_folders(out: Path) -> None:
    """A file where a folder above the trial folder should be (a study's arm folder, say)."""
    above = next((p for p in out.parents if p.exists()), None)
    if above is not None and not above.is_dir():
        raise ConfigError(
            f"{str(above)!r} is a file, where the folder of trial {str(out)!r} should be; move the "
            "file away and rerun the same command."
        )


def check_trial_folder(spec: TrialSpec) -> None:
    """Refuse a folder that holds a different trial (other settings or not a trial)."""
    out = Path(spec.out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"trial folder {str(out)!r} is a file; pass a folder path with --out.")
    _check_parent_folders(out)
    if (out / "study.json").exists():
        raise ConfigError(
            f"{str(out)!r} is a study folder (it has study.json); give the trial its own --out folder."
        )
    old = read_json(out / CONFIG_FILE)
    if not isinstance(old, dict) or "fingerprint" not in old:
        if not (out.is_dir() and any(not p.name.startswith(".") for p in out.iterdir())):
            return
        if not any((out / n).exists() for n in (CONFIG_FILE, STATUS_FILE, EVALUATION_FILE, MODEL_FILE,
                                                 CHECKPOINT_DIR)):
            raise ConfigError(
                f"{str(out)!r} is not empty and holds no drivefx trial (no readable config.json); "
                "use a new or empty --out folder."
            )
        # config.json is damaged: the other files record the fingerprint too; when they
        # agree with this trial, run_trial writes config.json again
        witnesses = {n: (read_json(out / n) or {}) for n in (STATUS_FILE, EVALUATION_FILE)}
        prints = {n: w.get("fingerprint") for n, w in witnesses.items()
                  if isinstance(w, dict) and w.get("fingerprint")}
        if prints and all(f == spec.fingerprint for f in prints.values()):
            return
        why = "missing" if not (out / CONFIG_FILE).exists() else "unreadable"
        if prints:
            raise ConfigError(
                f"{str(out)!r} holds a trial with other settings ({CONFIG_FILE} is {why}; "
                f"{' and '.join(prints)} record another fingerprint); rerun with the same settings "
                "to resume it, or use another --out folder."
            )
        if (out / CHECKPOINT_DIR).exists() and not (out / STATUS_FILE).exists() \
                and not (out / EVALUATION_FILE).exists():
            return  # only checkpoints left: resuming from them is all that can be done
        raise ConfigError(
            f"{str(out)!r}: {CONFIG_FILE} is {why} and no other file of the trial records its "
            f"settings ({STATUS_FILE}, {EVALUATION_FILE} are unreadable too); restore {CONFIG_FILE} "
            "from a backup, or move the folder aside to train this trial again."
        )
    if old.get("fingerprint") != spec.fingerprint:
        refuse_other_settings(
            f"{str(out)!r} already holds a trial", old.get("settings", {}), spec.settings(),
            "rerun with the same settings to resume it, or use another --out folder.",
        )
