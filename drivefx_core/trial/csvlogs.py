"""A trial's CSV logs: ``eval_curve.csv``'s columns, atomic CSV writes, and SB3's
``progress.csv`` across a resume.

A resumed attempt trains again the steps after its checkpoint, so its logs are cut
back to that checkpoint first (:func:`logs_up_to`) and the earlier attempts' rows
joined with the new ones when it ends (:func:`merge_progress`).
"""

from __future__ import annotations

import contextlib
import csv
import io
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from drivefx_core.provenance import atomic_write_text, read_csv
from drivefx_core.trialfolder import EVAL_CURVE_FILE, PROGRESS_BEFORE_FILE, PROGRESS_FILE

#: the columns of eval_curve.csv, in order
CURVE_FIELDS = [
    "timesteps", "kind", "episodes", "mean_return", "std_return", "mean_survival_s",
    "mean_steps", "crash_rate", "off_road_rate", "time_limit_rate", "train_seconds",
]
# eval_curve.csv rows a resume keeps (up to the checkpoint); "final" is written again
CURVE_KEPT = ("untrained", "periodic")


def write_csv(path: Path, fields: Sequence[str], rows: Sequence[Mapping[str, Any]]) -> None:
    """``rows`` under the header ``fields`` (missing values empty), written atomically."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(fields), extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: r.get(k, "") for k in fields})
    atomic_write_text(path, buf.getvalue())


def union_fields(*field_lists: Sequence[str]) -> list[str]:
    """The fields of every list, each once, in the order first seen."""
    out: list[str] = []
    for fl in field_lists:
        out += [f for f in fl if f not in out]
    return out


def step_of(row: Mapping[str, str], key: str) -> float:
    """``row[key]`` as a number; NaN when it is empty or not a number."""
    try:
        return float(row.get(key) or "nan")
    except ValueError:
        return float("nan")


def logs_up_to(out: Path, resumed_from: int | None) -> list[dict[str, Any]]:
    """Cut the logs of trial folder ``out`` back to step ``resumed_from``; the curve rows kept.

    ``None`` (a start from scratch): every log of an earlier attempt is deleted. Else the
    SB3 rows up to the checkpoint move to ``PROGRESS_BEFORE_FILE`` (SB3 starts a new
    ``progress.csv``) and ``eval_curve.csv`` keeps its untrained and periodic rows up to it.
    """
    progress, before = out / PROGRESS_FILE, out / PROGRESS_BEFORE_FILE
    curve_fields, curve = read_csv(out / EVAL_CURVE_FILE)
    if resumed_from is None:
        for p in [progress, before, out / EVAL_CURVE_FILE, *out.glob("events.out.tfevents.*")]:
            with contextlib.suppress(OSError):
                p.unlink()
        return []
    # keep what was logged up to the checkpoint; the steps after it are trained again
    f1, r1 = read_csv(before)
    f2, r2 = read_csv(progress)
    rows = [r for r in r1 + r2 if step_of(r, "time/total_timesteps") <= resumed_from]
    fields = union_fields(f1, f2)
    if fields:
        write_csv(before, fields, rows)
    with contextlib.suppress(OSError):
        progress.unlink()
    kept = [r for r in curve if r.get("kind") in CURVE_KEPT and step_of(r, "timesteps") <= resumed_from]
    if curve_fields:
        write_csv(out / EVAL_CURVE_FILE, CURVE_FIELDS, kept)
    return kept


def merge_progress(out: Path) -> None:
    """After training: the rows of earlier attempts and this one's, in one ``progress.csv``."""
    progress, before = out / PROGRESS_FILE, out / PROGRESS_BEFORE_FILE
    if not before.exists():
        return
    f1, r1 = read_csv(before)
    f2, r2 = read_csv(progress)
    write_csv(progress, union_fields(f1, f2), r1 + r2)
    before.unlink()
