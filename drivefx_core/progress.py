"""A rich progress bar for SB3 training: steps, steps/s and ETA.

Shown only on a terminal (``sys.stderr.isatty()``) and when ``train.progress``
is true; ``DRIVEFX_NO_PROGRESS=1`` turns it off everywhere (tests, CI logs).
"""

from __future__ import annotations

import os
import sys

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from stable_baselines3.common.callbacks import BaseCallback


def progress_enabled(wanted: bool = True) -> bool:
    """Whether to draw a progress bar: asked for, on a terminal, not disabled by env var."""
    if not wanted or os.environ.get("DRIVEFX_NO_PROGRESS", "") not in ("", "0"):
        return False
    return sys.stderr.isatty()


class RichProgressCallback(BaseCallback):
    """Draw ``num_timesteps / target`` with steps/s and ETA while PPO learns.

    :param target: the trial's total steps (a resumed trial starts part-way).
    :param description: text before the bar, e.g. ``"sam_msnet seed 0"``.
    :param enabled: ``False`` makes the callback a no-op.
    """

    def __init__(self, target: int, description: str = "training", enabled: bool = True) -> None:
        super().__init__()
        self.target = int(target)
        self.description = description
        self.enabled = enabled
        self._progress: Progress | None = None
        self._task = None

    def _on_training_start(self) -> None:
        if not self.enabled:
            return
        self._progress = Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("steps"),
            TextColumn("{task.fields[rate]}"),
            TimeElapsedColumn(),
            TextColumn("ETA"),
            TimeRemainingColumn(),
            console=Console(stderr=True),
            transient=False,
        )
        self._progress.start()
        self._task = self._progress.add_task(
            self.description, total=self.target, completed=self.num_timesteps, rate="-- steps/s"
        )
        self._start_steps = self.num_timesteps

    def _on_step(self) -> bool:
        if self._progress is not None and self._task is not None:
            task = self._progress.tasks[0]
            elapsed = task.elapsed or 0.0
            done = self.num_timesteps - self._start_steps
            rate = f"{done / elapsed:.1f} steps/s" if elapsed > 0 else "-- steps/s"
            self._progress.update(self._task, completed=min(self.num_timesteps, self.target), rate=rate)
        return True

    def _on_training_end(self) -> None:
        if self._progress is not None:
            self._progress.update(self._task, completed=min(self.num_timesteps, self.target))
            self._progress.stop()
            self._progress = None
