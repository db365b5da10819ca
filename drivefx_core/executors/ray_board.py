"""The live table of a Ray run: each trial's state, steps and steps/s, read from its folder.

:class:`ProgressBoard` polls every trial folder of the run (``status.json`` through
:class:`~drivefx_core.trialfolder.TrialFolder`, the last row of ``progress.csv``) and
renders a rich table; :class:`~drivefx_core.executors.ray_executor.RayExecutor` shows it
while it waits for its tasks. It only reads: the executor and the trials write.
"""

from __future__ import annotations

import csv
import io
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from drivefx_core.trial import TrialResult, TrialSpec
from drivefx_core.trialfolder import PROGRESS_FILE, TrialFolder


def _last_csv_row(path: Path, tail_bytes: int = 8192) -> dict[str, str]:
    """The header and last complete row of a CSV, reading only its start and end."""
    try:
        with open(path, "rb") as fh:
            head = fh.readline()
            fh.seek(0, os.SEEK_END)
            fh.seek(max(len(head), fh.tell() - tail_bytes))
            tail = fh.read().decode("utf-8", "replace")
        header = head.decode("utf-8", "replace")
    except OSError:
        return {}
    lines = tail.split("\n")
    lines = [ln for ln in lines[:-1] if ln.strip()]  # the part after the last newline is unfinished
    if not header.endswith("\n") or not lines:
        return {}
    rows = list(csv.reader(io.StringIO(header + lines[-1] + "\n")))
    if len(rows) != 2 or len(rows[0]) != len(rows[1]):
        return {}
    return dict(zip(rows[0], rows[1], strict=True))


def _number(x: Any) -> float | None:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


@dataclass
class TrialProgress:
    """What the live table shows for one trial."""

    label: str
    seed: int
    state: str  # queued | running | done | failed | skipped
    phase: str = ""
    steps: int = 0
    total: int = 0
    steps_per_s: float | None = None
    attempt: int = 0  # attempts made by this run (2+: a worker died and Ray retried)
    error: str | None = None


def read_progress(folder: str | os.PathLike) -> dict[str, Any]:
    """``status.json`` plus steps done and steps/s from the last row of ``progress.csv``."""
    folder = Path(folder)
    status = TrialFolder(folder).read_status()
    row = _last_csv_row(folder / PROGRESS_FILE)
    logged = _number(row.get("time/total_timesteps"))
    steps = max(int(status.get("timesteps") or 0), int(logged or 0))
    return {
        "state": status.get("state"),
        "phase": status.get("phase") or "",
        "attempts": int(status.get("attempts") or 0),
        "steps": steps,
        "total": int(status.get("target_steps") or 0),
        "steps_per_s": _number(row.get("time/fps")),
        "error": status.get("error"),
        "pid": status.get("pid"),
    }


class ProgressBoard:
    """The state of every trial of a run, polled from its folder; renders a rich table."""

    def __init__(self, specs: Sequence[TrialSpec]) -> None:
        self.specs = list(specs)
        self.rows = [
            TrialProgress(s.label or s.extractor, s.seed, "queued",
                          total=int(s.config.get("train", {}).get("steps", 0)))
            for s in self.specs
        ]
        # attempts already in each folder: a higher count means this run's task started
        self.attempts0 = [read_progress(s.out)["attempts"] for s in self.specs]
        self.finished: set[int] = set()

    def finish(self, i: int, res: TrialResult) -> None:
        self.finished.add(i)
        p = read_progress(self.specs[i].out)
        row = self.rows[i]
        row.state = "skipped" if res.skipped else res.state
        row.phase, row.error = "", res.error
        row.steps = int(res.timesteps or p["steps"] or row.steps)
        row.attempt = max(0, p["attempts"] - self.attempts0[i])

    def poll(self) -> None:
        for i, spec in enumerate(self.specs):
            if i in self.finished:
                continue
            p = read_progress(spec.out)
            row = self.rows[i]
            row.attempt = max(0, p["attempts"] - self.attempts0[i])
            if row.attempt and p["state"] == "running":
                row.state, row.phase = "running", p["phase"]
                row.steps, row.steps_per_s = p["steps"], p["steps_per_s"]
                row.total = p["total"] or row.total

    def table(self) -> Any:
        from rich.table import Table

        t = Table(title="drivefx trials on Ray")
        for h, j in (("trial", "left"), ("state", "left"), ("steps", "right"),
                     ("steps/s", "right"), ("attempt", "right")):
            t.add_column(h, justify=j, no_wrap=h == "trial")
        style = {"done": "green", "skipped": "green", "failed": "red", "running": "cyan",
                 "interrupted": "yellow", "damaged": "yellow"}
        for r in self.rows:
            state = f"{r.state} ({r.phase})" if r.state == "running" and r.phase else r.state
            if r.state == "failed" and r.error:
                state = f"failed: {r.error[:60]}"
            t.add_row(
                f"{r.label} seed {r.seed}",
                f"[{style.get(r.state, 'dim')}]{state}[/]",
                f"{r.steps:,}/{r.total:,}",
                "" if r.steps_per_s is None or r.state != "running" else f"{r.steps_per_s:,.0f}",
                str(r.attempt) if r.attempt else "",
            )
        return t


__all__ = ["ProgressBoard", "TrialProgress", "read_progress"]
