"""Running a study: its trials through an executor, the scripted baselines, the summary files."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from drivefx_core.baselines import ensure_baselines
from drivefx_core.config import check_device
from drivefx_core.errors import (
    DiskFullError,
    DrivefxError,
    disk_full_cause,
    disk_full_message,
)
from drivefx_core.executors import Executor, LocalExecutor, resolve_executor
from drivefx_core.interrupt import stop_on_signals
from drivefx_core.progress import phase_bar
from drivefx_core.study.plan import plan_study, plan_train
from drivefx_core.study.record import StudyPlan, write_study_record
from drivefx_core.study.resume import study_lock
from drivefx_core.study.settings import ConfigSource
from drivefx_core.study.summary import Summary, summarize
from drivefx_core.trial import (
    TrialResult,
    run_trial,
)


def run_study(
    plan: StudyPlan,
    executor: Executor | str | None = None,
    on_result: Callable[[TrialResult], None] | None = None,
) -> Summary:
    """Run the plan's unfinished trials with ``executor`` and write the summary files.

    The local executor (the default) runs ``study.jobs`` trials at once, each in its own
    process (:class:`drivefx_core.executors.pool.LocalPoolExecutor`).
    """
    executor = resolve_executor(executor, jobs=plan.config.study.jobs, n_envs=plan.config.train.n_envs)
    try:
        write_study_record(plan)
        with stop_on_signals(), study_lock(plan.out):
            try:
                executor.run(plan.specs, on_result)
                _scripted_baselines(plan.out, progress=any(s.progress for s in plan.specs)
                                    and plan.config.train.progress)
            except BaseException:
                with contextlib.suppress(Exception):  # best effort: the first error is what counts
                    summarize(plan.out).write()
                raise
            summary = summarize(plan.out)
            summary.write()
    except OSError as exc:
        full = disk_full_cause(exc)
        if full is None or isinstance(exc, DrivefxError):
            raise
        raise DiskFullError(full.errno, disk_full_message(full, f"study {plan.out}")) from None
    return summary


def _scripted_baselines(out: Path, progress: bool = False) -> None:
    """Random-steering and lane-keeper rows (cached in baselines.json); a failure only warns."""
    try:
        with phase_bar("scripted baselines", total=0, enabled=progress) as bar:
            ensure_baselines(out, on_episode=bar.update)
    except Exception as exc:  # a baseline must never cost a finished study its summary
        import warnings

        warnings.warn(f"no scripted baselines for {out}: {type(exc).__name__}: {exc}", stacklevel=2)


def compare(
    extractors: Sequence[str] | None = None,
    *,
    steps: int | None = None,
    seeds: int | None = None,
    scenario: str | None = None,
    out: str | os.PathLike | None = None,
    config: ConfigSource = None,
    sets: Sequence[str] = (),
    overrides: Mapping[str, Any] | None = None,
    pretrained: bool | None = None,
    executor: Executor | str | None = None,
    progress: bool = False,
    on_result: Callable[[TrialResult], None] | None = None,
    command: Sequence[str] | None = None,
    jobs: int | None = None,
    allow_blind: Sequence[str] = (),
) -> Summary:
    """Train and evaluate every (extractor, seed) and summarise them; resumable.

    :param extractors: registered names; ``None``: ``study.extractors`` (the paper's four).
    :param steps: training steps per trial (``train.steps``).
    :param seeds: number of seeds per extractor (``study.seeds``), seeds 0..K-1.
    :param scenario: scenario name (``env.scenario``).
    :param out: the study folder.
    :param config: a TOML/YAML path, a :class:`~drivefx_core.config.Config` or a dict.
    :param sets: ``--set`` strings (``"ppo.n_steps=256"``).
    :param overrides: a dict of dotted or nested keys, e.g. ``{"ppo.learning_rate": 1e-4}``.
    :param pretrained: pretrained variants where weights exist (the paper's Fig. 7).
    :param executor: an :class:`Executor`, or ``"local"`` (default) / ``"ray"``
        (:mod:`drivefx_core.executors`; docs/scaling.md).
    :param jobs: local executor: trials at once, each in its own process (``study.jobs``; 0 = auto).
    :param allow_blind: arms to train even if the signal check refuses them (``"all"``: every arm).
    """
    executor = resolve_executor(executor, progress)  # before planning: a missing Ray fails fast
    plan = plan_study(
        extractors, steps=steps, seeds=seeds, scenario=scenario, out=out, config=config,
        sets=sets, overrides=overrides, pretrained=pretrained,
        command=command, progress=progress, jobs=jobs, allow_blind=allow_blind,
    )
    if isinstance(executor, LocalExecutor):  # trials run here (a Ray worker checks its own)
        check_device(plan.config.ppo.device)
    return run_study(plan, executor, on_result)


def train(extractor: str, **kwargs: Any) -> TrialResult:
    """Train and evaluate one trial (``plan_train`` arguments); resumes an unfinished folder."""
    return run_trial(plan_train(extractor, **kwargs))
