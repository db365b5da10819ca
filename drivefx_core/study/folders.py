"""The study folder: its file names and the checks of an output path."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from drivefx_core.config import Config
from drivefx_core.errors import ConfigError
from drivefx_core.provenance import read_json
from drivefx_core.trialfolder import CONFIG_FILE, STATUS_FILE

STUDY_FILE = "study.json"


SUMMARY_CSV = "summary.csv"


SUMMARY_MD = "summary.md"


LOCK_FILE = "study.lock"


#: written by ``drivefx export`` into its copy: the copy holds results, not models
EXPORT_FILE = "export.json"


STUDY_FORMAT = 1


def is_export(out: str | os.PathLike) -> bool:
    """``out`` is the results-only copy of a study (``drivefx export``): no models, no checkpoints."""
    return (Path(out) / EXPORT_FILE).is_file()


def export_source(out: str | os.PathLike) -> str:
    """The study folder an export was copied from, as its ``export.json`` records it."""
    record = read_json(Path(out) / EXPORT_FILE)
    source = record.get("source") if isinstance(record, dict) else None
    return str(source) if source else "the study it was exported from"


def check_out_arg(out: str | os.PathLike | None, what: str = "--out") -> None:
    """An empty ``--out ''`` would write into the current folder: refuse it."""
    if out is not None and not str(out).strip():
        raise ConfigError(f"{what} is empty; pass a folder path (e.g. {what} studies/demo) or leave "
                          f"{what} out for the default folder.")


def check_out_dir(out: str | os.PathLike, *, what: str = "output folder") -> Path:
    """Refuse an output path that is a file or cannot be written; create the folder."""
    p = Path(out).expanduser()
    if p.exists() and not p.is_dir():
        raise ConfigError(f"{what} {str(p)!r} is a file, not a folder; pass a folder path with --out.")
    parent = p
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise ConfigError(f"{what} {str(p)!r} cannot be created: {str(parent)!r} is a file.")
    try:
        p.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".drivefx-write-test-", dir=p)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise ConfigError(
            f"{what} {str(p)!r} is not writable ({exc.strerror or type(exc).__name__}); "
            "choose another --out folder."
        ) from None
    return p


def check_out_early(out: str | os.PathLike, *, what: str = "output folder") -> None:
    """The refusals of an output path that need no plan, before any extractor is built (O02):
    a file, under a file, an export, or a non-empty folder with no study or trial in it.
    Creates nothing; :func:`check_out_dir` and the resume checks run after planning."""
    p = Path(out).expanduser()
    if p.exists() and not p.is_dir():
        raise ConfigError(f"{what} {str(p)!r} is a file, not a folder; pass a folder path with --out.")
    parent = p
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if parent.exists() and not parent.is_dir():
        raise ConfigError(f"{what} {str(p)!r} cannot be created: {str(parent)!r} is a file.")
    if not p.is_dir() or is_export(p) or (p / STUDY_FILE).exists() or (p / CONFIG_FILE).exists():
        return  # the resume checks say what these are, with the plan's settings
    try:
        entries = [e for e in p.iterdir() if not e.name.startswith(".")]
    except OSError:
        return  # check_out_dir names what is wrong with it
    if entries and not any(p.glob(f"*/seed_*/{STATUS_FILE}")):
        raise ConfigError(
            f"{what} {str(p)!r} is not empty and holds no drivefx study (study.json); "
            "use a new or empty --out folder."
        )


def default_study_dir(config: Config) -> Path:
    """``studies/<scenario>_<steps>`` (``-pretrained`` appended for pretrained studies)."""
    suffix = "-pretrained" if config.study.pretrained else ""
    return Path("studies") / f"{config.env.scenario}_{config.train.steps}{suffix}"
