"""Progress through every phase of a trial, with an ETA learned from the trial's own phase times.

A trial goes through: the untrained evaluation, then rollouts and PPO updates (SB3's
``learn``: collect ``n_steps x n_envs`` steps, then ``n_epochs`` over them), a periodic
evaluation every ``eval.freq`` steps (at the start of a rollout), and the final
evaluation. :class:`RichProgressCallback` draws one line per trial: the steps, the phase
it is in (``rollout 2/4``, ``update 2/4``, ``periodic eval 1/2 episodes``, ...) and an ETA
for the whole trial, from :class:`EtaModel`:

* seconds per rollout step, measured over every rollout so far (periodic evaluations
  excluded);
* seconds per update (from the end of a rollout to the start of the next, evaluations
  excluded, checkpoints included), the mean over every update so far;
* seconds per evaluation episode, from the latest evaluation (the untrained one first);

and the schedule that is left (rollouts and updates to the target steps, the periodic
evaluations ``eval.freq`` asks for, the final evaluation's episodes). Until the first
rollout and update have been measured the ETA says ``measuring``. Within a phase it
counts down with the clock (an update has no callback of its own).

The study draws its own phases after the trials (:func:`phase_bar`: the scripted
baselines, episode by episode, and the report).

Shown only on a terminal (``sys.stderr.isatty()``) and when ``train.progress`` is true;
``DRIVEFX_NO_PROGRESS=1`` turns it off everywhere (tests, CI logs).
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
import time
from collections.abc import Callable, Iterator
from typing import Any

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    ProgressColumn,
    SpinnerColumn,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.text import Text
from stable_baselines3.common.callbacks import BaseCallback


def progress_enabled(wanted: bool = True) -> bool:
    """Whether to draw a progress bar: asked for, on a terminal, not disabled by env var."""
    if not wanted or os.environ.get("DRIVEFX_NO_PROGRESS", "") not in ("", "0"):
        return False
    return sys.stderr.isatty()


def format_seconds(seconds: float | None) -> str:
    """``0:01:05``; ``measuring`` when not known yet."""
    if seconds is None or not math.isfinite(seconds):
        return "measuring"
    s = int(round(max(0.0, seconds)))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


class _Mean:
    """A weighted running mean (seconds per step, per update), the first sample left out once
    there are others: it carries the warm-up (oneDNN primitives, first renders, allocator),
    which on a short trial is a large share of the time and would inflate every estimate."""

    def __init__(self) -> None:
        self.total = 0.0
        self.weight = 0.0
        self.samples = 0
        self.first: tuple[float, float] | None = None

    def add(self, seconds: float, weight: float = 1.0) -> None:
        if weight > 0 and seconds >= 0:
            self.total += seconds
            self.weight += weight
            self.samples += 1
            if self.first is None:
                self.first = (seconds, weight)

    @property
    def value(self) -> float | None:
        if self.samples > 1 and self.first is not None and self.weight > self.first[1]:
            return (self.total - self.first[0]) / (self.weight - self.first[1])
        return self.total / self.weight if self.weight > 0 else None


class EtaModel:
    """Seconds left in a trial, from its measured phase times and the schedule left.

    Fed with events (:meth:`eval_start`, :meth:`episode_done`, :meth:`eval_end`,
    :meth:`training_start`, :meth:`rollout_start`, :meth:`step`, :meth:`rollout_end`,
    :meth:`training_end`); :meth:`remaining` is ``None`` while a rate it needs is unmeasured.

    :param target: the trial's total steps.
    :param final_episodes: episodes of the final evaluation.
    :param clock: seconds (``time.monotonic``; a test passes its own).
    """

    def __init__(self, target: int, final_episodes: int = 0, rollout_size: int = 0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.target = int(target)
        self.final_episodes = int(final_episodes)
        self.clock = clock
        self.rollout_size = int(rollout_size)  # n_steps x n_envs (the model's, when training starts)
        self.eval_freq = 0
        self.periodic_episodes = 0
        self.last_eval = 0  # step of the last periodic evaluation
        self.steps = 0
        self.phase = "starting"  # starting | rollout | update | trained | done (an evaluation on top)
        self.rollouts_done = 0
        self.step_s = _Mean()
        self.update_s = _Mean()
        self.episode_s: float | None = None  # the latest evaluation's seconds per episode
        self._t0 = clock()
        self._rollout_steps0 = 0
        self._update_t0: float | None = None
        # the evaluation in progress, if any
        self.eval_kind: str | None = None
        self.eval_total = 0
        self.eval_done = 0
        self._eval_t0 = 0.0
        self._eval_last = 0.0

    # -- events
    def training_start(self, steps: int, rollout_size: int, eval_freq: int = 0,
                       periodic_episodes: int = 0, last_eval: int = 0) -> None:
        self.steps, self.rollout_size = int(steps), max(1, int(rollout_size))
        self.eval_freq, self.periodic_episodes = int(eval_freq or 0), int(periodic_episodes or 0)
        self.last_eval = int(last_eval)

    def rollout_start(self, steps: int) -> None:
        now = self.clock()
        self._end_update(now)
        self.phase, self.steps, self._rollout_steps0 = "rollout", int(steps), int(steps)
        self._rollout_t0 = now

    def step(self, steps: int) -> None:
        self.steps = int(steps)

    def rollout_end(self, steps: int) -> None:
        now = self.clock()
        self.steps = int(steps)
        if self.phase == "rollout":
            n = self.steps - self._rollout_steps0
            if n > 0:
                self.step_s.add(now - self._rollout_t0, n)
            self.rollouts_done += 1
        self.phase, self._update_t0 = "update", now

    def training_end(self, steps: int) -> None:
        self._end_update(self.clock())
        self.steps = int(steps)
        self.phase = "trained"

    def eval_start(self, kind: str, episodes: int) -> None:
        now = self.clock()
        if kind == "periodic":
            self._end_update(now)  # the evaluation runs at the start of a rollout, after the update
        self.eval_kind, self.eval_total, self.eval_done = kind, int(episodes), 0
        self._eval_t0 = self._eval_last = now

    def episode_done(self) -> None:
        self.eval_done += 1
        self._eval_last = self.clock()

    def eval_end(self) -> None:
        now = self.clock()
        if self.eval_done > 0:
            self.episode_s = (now - self._eval_t0) / self.eval_done
        if self.eval_kind == "periodic":
            self.last_eval = self.steps
        elif self.eval_kind == "final":
            self.phase = "done"
        self.eval_kind = None

    def _end_update(self, now: float) -> None:
        if self._update_t0 is not None:
            self.update_s.add(now - self._update_t0)
            self._update_t0 = None

    # -- the estimate
    def _episode_rate(self) -> float | None:
        if self.eval_kind is not None and self.eval_done > 0:
            return (self._eval_last - self._eval_t0) / self.eval_done
        return self.episode_s

    def _schedule(self, start: int, check_first: bool) -> tuple[int, int, int]:
        """(rollouts, updates, periodic evaluations) from a rollout start at step ``start``."""
        size, start = max(1, self.rollout_size), int(start)
        if start >= self.target:
            return 0, 0, 0
        rollouts = math.ceil((self.target - start) / size)  # rollout k starts at start + k * size
        evals, last, k = 0, self.last_eval, 0 if check_first else 1
        while self.eval_freq and k < rollouts:
            k = max(k, math.ceil((last + self.eval_freq - start) / size))
            if k >= rollouts:
                break
            evals, last, k = evals + 1, start + k * size, k + 1
        return rollouts, rollouts, evals

    def remaining(self, now: float | None = None) -> float | None:
        """Seconds left until the trial's final evaluation ends; ``None`` while unmeasured."""
        now = self.clock() if now is None else now
        ep = self._episode_rate()
        step_s, update_s = self.step_s.value, self.update_s.value
        need: list[float | None] = []
        seconds = 0.0
        if self.eval_kind is not None:  # the evaluation in progress
            left = self.eval_total - self.eval_done
            need.append(ep)
            if ep is not None:
                seconds += max(0.0, left * ep - (now - self._eval_last))
        phase = self.phase
        if phase == "done" or self.eval_kind == "final":
            pass
        elif phase == "trained":
            need.append(ep)
            seconds += self.final_episodes * (ep or 0.0)
        else:
            if phase == "rollout":
                size = max(1, self.rollout_size)
                left_steps = max(0, self._rollout_steps0 + size - self.steps)
                need += [step_s, update_s]
                seconds += left_steps * (step_s or 0.0) + (update_s or 0.0)
                start, check = self._rollout_steps0 + size, True
            elif phase == "update" and self.eval_kind is None:
                need.append(update_s)
                if update_s is not None and self._update_t0 is not None:
                    seconds += max(0.0, update_s - (now - self._update_t0))
                start, check = self.steps, True
            elif phase == "update":  # a periodic evaluation at this rollout's start
                start, check = self.steps, False
            else:  # starting: the untrained evaluation, or before the first rollout
                start, check = self.steps, True
            rollouts, updates, evals = self._schedule(start, check)
            if rollouts:
                need += [step_s, update_s]
            if evals:
                need.append(ep)
            seconds += rollouts * self.rollout_size * (step_s or 0.0) + updates * (update_s or 0.0)
            seconds += evals * self.periodic_episodes * (ep or 0.0)
            if self.final_episodes:
                need.append(ep)
                seconds += self.final_episodes * (ep or 0.0)
        if any(x is None for x in need):
            return None
        return seconds

    def describe(self) -> str:
        """The phase in words: ``rollout 2/4``, ``update 2/4``, ``final eval 3/10 episodes``."""
        if self.eval_kind is not None:
            return f"{self.eval_kind} eval {self.eval_done}/{self.eval_total} episodes"
        total = max(1, math.ceil(self.target / max(1, self.rollout_size))) if self.rollout_size else 0
        if self.phase == "rollout":
            return f"rollout {self.rollouts_done + 1}/{total}"
        if self.phase == "update":
            return f"update {self.rollouts_done}/{total}"
        if self.phase == "trained":
            return "trained"
        return self.phase


class _EtaColumn(ProgressColumn):
    """``ETA 0:01:05`` for the whole trial, from the task's :class:`EtaModel`."""

    max_refresh = 0.5

    def render(self, task: Any) -> Text:
        model = task.fields.get("eta")
        left = model.remaining() if model is not None else None
        return Text(f"ETA {format_seconds(left)}", style="progress.remaining")


class _PhaseColumn(ProgressColumn):
    def render(self, task: Any) -> Text:
        model = task.fields.get("eta")
        return Text(model.describe() if model is not None else "", style="cyan")


class RichProgressCallback(BaseCallback):
    """One line per trial: steps, phase, steps/s, elapsed and the trial's ETA (:class:`EtaModel`).

    The trial calls :meth:`evaluating` around each evaluation (untrained, periodic, final)
    and :meth:`stop` at its end; as an SB3 callback it follows the rollouts and updates.

    :param target: the trial's total steps (a resumed trial starts part-way).
    :param description: text before the bar, e.g. ``"sam_msnet seed 0"``.
    :param enabled: ``False`` draws nothing (the ETA model still runs).
    :param final_episodes: episodes of the final evaluation.
    :param eval_freq: steps between periodic evaluations (0: none).
    :param periodic_episodes: episodes of a periodic evaluation.
    :param rollout_size: ``n_steps x n_envs`` (the model's replaces it when training starts).
    """

    def __init__(self, target: int, description: str = "training", enabled: bool = True,
                 final_episodes: int = 0, eval_freq: int = 0, periodic_episodes: int = 0,
                 rollout_size: int = 0) -> None:
        super().__init__()
        self.target = int(target)
        self.description = description
        self.enabled = enabled
        self.eta = EtaModel(target, final_episodes, rollout_size)
        self.eval_freq, self.periodic_episodes = int(eval_freq or 0), int(periodic_episodes or 0)
        self._progress: Progress | None = None
        self._task: Any = None
        self._stopped = False

    # -- the bar
    def _start_bar(self, steps: int = 0) -> None:
        if not self.enabled or self._progress is not None or self._stopped:
            return
        self._progress = Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(bar_width=20),
            MofNCompleteColumn(),
            TextColumn("steps"),
            _PhaseColumn(),
            TextColumn("{task.fields[rate]}"),
            TimeElapsedColumn(),
            _EtaColumn(),
            console=Console(stderr=True),
            transient=False,
            refresh_per_second=4,
        )
        self._progress.start()
        self._task = self._progress.add_task(self.description, total=self.target,
                                             completed=min(steps, self.target), rate="", eta=self.eta)

    def _refresh(self, **fields: Any) -> None:
        if self._progress is not None and self._task is not None:
            self._progress.update(self._task, completed=min(self.eta.steps, self.target), **fields)
            phase = self.eta.describe()
            if phase.split(" ")[0] != getattr(self, "_shown_phase", None):
                # a new phase is drawn at once: one shorter than the 4 Hz refresh (a fast
                # evaluation) would otherwise never be on screen
                self._shown_phase = phase.split(" ")[0]
                self._progress.refresh()

    def _rate(self) -> str:
        v = self.eta.step_s.value
        return f"{1.0 / v:.1f} steps/s" if v else ""

    @contextlib.contextmanager
    def evaluating(self, kind: str, episodes: int) -> Iterator[Callable[..., None]]:
        """Around an evaluation: yields the ``on_episode`` hook for :func:`~drivefx_core.evaluation.evaluate`."""
        self._start_bar(self.eta.steps)
        self.eta.eval_start(kind, episodes)
        self._refresh()

        def on_episode(*_args: Any) -> None:
            self.eta.episode_done()
            self._refresh()

        try:
            yield on_episode
        finally:
            self.eta.eval_end()
            self._refresh()

    def stop(self) -> None:
        """The trial ended (or failed): draw the last state and leave the line on screen."""
        if self._progress is not None:
            self._refresh()
            self._progress.stop()
            self._progress = None
        self._stopped = True

    # -- SB3's hooks
    def _on_training_start(self) -> None:
        m = self.model
        rollout = int(getattr(m, "n_steps", 0) or 0) * int(getattr(m, "n_envs", 1) or 1)
        last = self.num_timesteps - (self.num_timesteps % self.eval_freq) if self.eval_freq else 0
        self.eta.training_start(self.num_timesteps, rollout or 1, self.eval_freq, self.periodic_episodes,
                                last_eval=last)
        self._start_bar(self.num_timesteps)
        self._refresh()

    def _on_rollout_start(self) -> None:
        self.eta.rollout_start(self.num_timesteps)
        self._refresh()

    def _on_step(self) -> bool:
        self.eta.step(self.num_timesteps)
        self._refresh(rate=self._rate())
        return True

    def _on_rollout_end(self) -> None:
        self.eta.rollout_end(self.num_timesteps)
        self._refresh(rate=self._rate())

    def _on_training_end(self) -> None:
        self.eta.training_end(self.num_timesteps)
        self._refresh()


@contextlib.contextmanager
def nullevaluating(*_args: Any) -> Iterator[None]:
    """What :meth:`RichProgressCallback.evaluating` is without a progress callback."""
    yield None


def evaluating(progress: RichProgressCallback | None, kind: str, episodes: int) -> Any:
    """``progress.evaluating(kind, episodes)``, or a context yielding ``None`` without one."""
    return progress.evaluating(kind, episodes) if progress is not None else nullevaluating()


class PhaseBar:
    """A study-level phase (the scripted baselines, the report): ``done/total`` with an ETA from
    the rate so far, drawn from the first :meth:`update` with work to do; or a spinner."""

    def __init__(self, description: str, unit: str = "episodes", enabled: bool = True) -> None:
        self.description, self.unit, self.enabled = description, unit, enabled
        self._progress: Progress | None = None
        self._task: Any = None

    def start(self, total: int | None) -> None:
        if not self.enabled or self._progress is not None:
            return
        columns: list[Any] = [SpinnerColumn(), TextColumn("[bold]{task.description}")]
        if total is not None:
            columns += [BarColumn(bar_width=20), MofNCompleteColumn(), TextColumn(self.unit),
                        TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn()]
        else:
            columns += [TimeElapsedColumn()]
        self._progress = Progress(*columns, console=Console(stderr=True), transient=False,
                                  refresh_per_second=4)
        self._task = self._progress.add_task(self.description, total=total)
        self._progress.start()

    def update(self, done: int, total: int | None = None) -> None:
        if total:
            self.start(total)
        if self._progress is not None:
            self._progress.update(self._task, completed=done, **({"total": total} if total else {}))

    def advance(self, *_args: Any) -> None:
        """One more done (an ``on_episode`` hook)."""
        self.done = getattr(self, "done", 0) + 1
        if self._progress is not None:
            self._progress.update(self._task, completed=self.done)

    def stop(self) -> None:
        if self._progress is not None:
            task = self._progress.tasks[0]
            if task.total is None:
                self._progress.update(self._task, total=1, completed=1)
            self._progress.stop()
            self._progress = None


@contextlib.contextmanager
def phase_bar(description: str, total: int | None = None, unit: str = "episodes",
              enabled: bool = True) -> Iterator[PhaseBar]:
    """A :class:`PhaseBar` for ``description``: ``total=None`` draws a spinner with the elapsed
    time at once; a number (0: told later, by ``update``) draws a bar when there is work.
    Nothing is drawn unless enabled and on a terminal (:func:`progress_enabled`)."""
    bar = PhaseBar(description, unit, enabled=enabled and progress_enabled())
    if total is None:
        bar.start(None)
    elif total > 0:
        bar.start(total)
    try:
        yield bar
    finally:
        bar.stop()
