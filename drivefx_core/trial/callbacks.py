"""The SB3 callbacks of a trial's ``model.learn``: atomic checkpoints, periodic evaluation, its clock.

Module-level classes (not closures), so they are importable by name. They act on the
attempt that trains (:class:`TrainingRun`: the folder, the curve rows and the
progress line of :class:`~drivefx_core.trial.attempt._TrialRun`), described here as a
protocol so this module does not import the one that uses it.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Protocol

from stable_baselines3.common.callbacks import BaseCallback

from drivefx_core.evaluation import Evaluation, evaluate
from drivefx_core.progress import RichProgressCallback, evaluating
from drivefx_core.trial.csvlogs import step_of
from drivefx_core.trial.results import checkpoints
from drivefx_core.trialfolder import TRAIN_SECONDS_KEY


class TrainingRun(Protocol):
    """What the callbacks use of the attempt that trains."""

    out: Path
    scenario: str
    curve: list[dict[str, Any]]
    progress: RichProgressCallback | None

    def save_checkpoint(self, model: Any, train_seconds: float, keep: int) -> None: ...

    def add_curve_row(self, timesteps: int, ev: Evaluation, kind: str,
                      train_seconds: float | None = None) -> None: ...


class Clock:
    """Training time of this attempt, periodic evaluation excluded."""

    def __init__(self, before: float) -> None:
        self.before = before  # train seconds of earlier attempts (up to the resumed checkpoint)
        self.start = time.perf_counter()
        self.eval_seconds = 0.0

    def train_seconds(self) -> float:
        return self.before + time.perf_counter() - self.start - self.eval_seconds


class AtomicCheckpoint(BaseCallback):
    """Save ``checkpoints/step_<N>.zip`` after an update, every ``freq`` env steps.

    Saved at the start of a rollout (right after the previous update), so a
    checkpoint never holds half a rollout. Written to a temporary file then
    ``os.replace``d; only the ``keep`` newest are kept.
    """

    def __init__(self, trial: TrainingRun, freq: int, keep: int, clock: Clock) -> None:
        super().__init__()
        self.trial, self.freq, self.keep, self.clock = trial, freq, keep, clock

    def _on_training_start(self) -> None:
        self.last = self.num_timesteps
        self.consistent: tuple[int, float] | None = (self.num_timesteps, self.clock.train_seconds())

    def _on_rollout_start(self) -> None:
        # the weights now match num_timesteps exactly (an update just ended): an
        # interrupted rollout can still be checkpointed at this step (see interrupt_checkpoint)
        self.consistent = (self.num_timesteps, self.clock.train_seconds())
        if self.freq and self.num_timesteps - self.last >= self.freq:
            self.last = self.num_timesteps
            self.trial.save_checkpoint(self.model, self.clock.train_seconds(), self.keep)

    def _on_rollout_end(self) -> None:
        self.consistent = None  # the update that follows changes the weights step by step
        # the trial's training time so far (periodic evaluation excluded, earlier attempts
        # included): progress.csv's row of this rollout, which `drivefx status` reads live
        self.logger.record(TRAIN_SECONDS_KEY, round(self.clock.train_seconds(), 3))

    def _on_step(self) -> bool:
        return True

    def interrupt_checkpoint(self) -> int | None:
        """On a stop signal: save the weights of the last finished update; its step or None.

        The interrupted rollout's steps are dropped (a rerun collects them again), so
        the checkpoint equals one written at that step. Nothing is saved during an
        update (the weights are half updated) or when the step is saved already.
        """
        if self.consistent is None:
            return None
        steps, seconds = self.consistent
        if steps <= 0 or any(n == steps for n, _ in checkpoints(self.trial.out)):
            return steps if steps > 0 else None
        now = self.model.num_timesteps
        self.model.num_timesteps = steps
        try:
            self.trial.save_checkpoint(self.model, seconds, self.keep)
        finally:
            self.model.num_timesteps = now
        return steps


class PeriodicEval(BaseCallback):
    """Evaluate on the fixed eval seeds every ``freq`` env steps; rows go to eval_curve.csv."""

    def __init__(self, trial: TrainingRun, env: Any, freq: int, seeds: list[int], deterministic: bool, clock: Clock) -> None:
        super().__init__()
        self.trial, self.env, self.freq, self.seeds = trial, env, freq, seeds
        self.deterministic, self.clock = deterministic, clock

    def _on_training_start(self) -> None:
        # count from the last evaluation on record, not from the resume step: a run
        # stopped between a checkpoint and the evaluation at the same step does that
        # evaluation when it resumes, as an uninterrupted run would have
        done = [step_of(r, "timesteps") for r in self.trial.curve if r.get("kind") == "periodic"]
        done = [int(x) for x in done if x == x and x <= self.num_timesteps]
        self.last = max(done, default=0)

    def _on_rollout_start(self) -> None:
        if self.freq and self.num_timesteps - self.last >= self.freq:
            self.last = self.num_timesteps
            t0 = time.perf_counter()
            with evaluating(self.trial.progress, "periodic", len(self.seeds)) as on_episode:
                ev = evaluate(self.model, self.trial.scenario, seeds=self.seeds, env=self.env,
                              deterministic=self.deterministic, on_episode=on_episode)
            self.trial.add_curve_row(self.num_timesteps, ev, "periodic")
            self.logger.record("eval/mean_return", ev.mean_return)
            self.logger.record("eval/mean_survival_s", ev.mean_survival_s)
            self.logger.record("eval/crash_rate", ev.crash_rate)
            self.clock.eval_seconds += time.perf_counter() - t0

    def _on_step(self) -> bool:
        return True
