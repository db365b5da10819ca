"""Copy a study's small files, the ones worth committing, to another folder (``drivefx export``).

What is copied: the study's ``study.json``, ``baselines.json``, its
``report/`` folder, its ``robustness/`` folder (``drivefx robustness``: the matrix and every
cell's evaluation, so the matrix can be recomputed and its report section rebuilt), its
``media/`` folder (the recorded episode GIFs and attention maps, when there are any), and per
trial the files that hold its settings and results (:data:`TRIAL_FILES`). Never models,
checkpoints or TensorBoard events. The copy is a study folder: ``drivefx report DEST``
rebuilds the report from it alone.

What is written: ``export.json`` (where and when the copy was taken; it marks the folder as
results only, so ``drivefx compare`` refuses to resume into it), and ``summary.csv``/``.md``
computed from the copied trials. The study's own summary is not copied: a running compare
writes it when it ends, so mid-study it describes fewer trials than the copy holds.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from drivefx_core.baselines import BASELINES_FILE
from drivefx_core.errors import ConfigError
from drivefx_core.provenance import atomic_write_json, now_iso, read_json
from drivefx_core.study import EXPORT_FILE, SUMMARY_CSV, SUMMARY_MD, summarize
from drivefx_core.study.folders import export_source, is_export
from drivefx_core.trialfolder import DONE, SMALL_FILES, DamagedTrialError, TrialFolder
from drivefx_core.version import __version__

STUDY_FILES = ("study.json", BASELINES_FILE)
TRIAL_FILES = SMALL_FILES
REPORT_DIR = "report"
ROBUSTNESS_DIR = "robustness"  # drivefx_core.robustness.matrix.ROBUSTNESS_DIR (not imported: a lower layer)
ROBUSTNESS_SUFFIXES = (".json", ".csv", ".png")
MEDIA_DIR = "media"  # drivefx_core.report.media.MEDIA_DIR: the replayed episodes the report shows
MEDIA_SUFFIXES = (".json", ".gif", ".png")


def export_study(study: str | os.PathLike, dest: str | os.PathLike, *, report: bool = True) -> list[Path]:
    """Copy the small files of ``study`` into ``dest``; returns the files written.

    ``dest`` must be new, empty, or an earlier export of the same study (same settings
    fingerprint), which is updated. Raises ``ConfigError`` (one line) otherwise.
    """
    src, dst = Path(study).expanduser(), Path(dest).expanduser()
    record = read_json(src / "study.json")
    if not isinstance(record, dict):
        raise ConfigError(f"{str(src)!r} is not a study folder (no readable study.json); "
                          "pass the --out folder of a drivefx compare.")
    if dst.resolve() == src.resolve():
        raise ConfigError(f"the export folder {str(dst)!r} is the study itself; choose another folder.")
    if dst.exists():
        if not dst.is_dir():
            raise ConfigError(f"export folder {str(dst)!r} is a file; pass a folder path.")
        old = read_json(dst / "study.json")
        if old is None and any(not p.name.startswith(".") for p in dst.iterdir()):
            raise ConfigError(f"export folder {str(dst)!r} is not empty and holds no study; "
                              "use a new or empty folder.")
        if old is not None and old.get("settings_fingerprint") != record.get("settings_fingerprint"):
            raise ConfigError(f"export folder {str(dst)!r} holds another study (other settings); "
                              "use a new or empty folder.")
    # what compare checks, before anything is copied: a changed evaluation.json is not published (DM14e)
    source_of = export_source(src) if is_export(src) else None
    for t in record.get("trials", []):
        folder = TrialFolder(src / t["folder"])
        if folder.read_status().get("state") == DONE:
            try:
                folder.open_finished(model=False, export_of=source_of)
            except DamagedTrialError as exc:
                raise DamagedTrialError(f"export refused: {exc}") from None
    written: list[Path] = []

    def copy(rel: Path) -> None:
        if (src / rel).is_file():
            (dst / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src / rel, dst / rel)
            written.append(dst / rel)

    _remove_stale_trials(dst, record)
    for name in STUDY_FILES:
        copy(Path(name))
    for t in record.get("trials", []):
        for name in TRIAL_FILES:
            copy(Path(t["folder"]) / name)
    atomic_write_json(dst / EXPORT_FILE, {
        "source": str(src.resolve()), "exported_at": now_iso(), "drivefx": __version__,
    })
    written.append(dst / EXPORT_FILE)
    summarize(dst).write()  # from the copied trials (export.json present: done on evaluations)
    written += [dst / SUMMARY_CSV, dst / SUMMARY_MD]
    if report and (src / REPORT_DIR).is_dir():
        for p in sorted((src / REPORT_DIR).iterdir()):
            if p.is_file():
                copy(Path(REPORT_DIR) / p.name)
    for folder, suffixes in ((ROBUSTNESS_DIR, ROBUSTNESS_SUFFIXES), (MEDIA_DIR, MEDIA_SUFFIXES)):
        if (src / folder).is_dir():
            for p in sorted((src / folder).rglob("*")):
                if p.is_file() and p.suffix in suffixes:
                    copy(p.relative_to(src))
    return written


def _remove_stale_trials(dst: Path, record: dict) -> None:
    """An earlier export's trial folders that this study does not have (X17): removed, so the
    committed folder holds no results of another study. Only folders the old study.json listed."""
    old = read_json(dst / "study.json")
    if not isinstance(old, dict):
        return
    keep = {t.get("folder") for t in record.get("trials", [])}
    for t in old.get("trials", []):
        rel = t.get("folder") if isinstance(t, dict) else None
        if not isinstance(rel, str) or rel in keep or ".." in Path(rel).parts or Path(rel).is_absolute():
            continue
        shutil.rmtree(dst / rel, ignore_errors=True)
        arm = (dst / rel).parent
        if arm != dst and arm.is_dir() and not any(arm.iterdir()):
            arm.rmdir()


__all__ = ["STUDY_FILES", "TRIAL_FILES", "export_study"]
