"""Executors: where the trials of a study run.

* ``local`` (:class:`drivefx_core.executors.local.LocalExecutor`): one after another in this
  process, or ``study.jobs`` at once, one process each
  (:class:`drivefx_core.executors.pool.LocalPoolExecutor`).
* ``ray`` (:class:`drivefx_core.executors.ray_executor.RayExecutor`): one Ray task per
  trial on a local or multi-node Ray cluster (the ``drivefx[ray]`` extra; docs/scaling.md).

Both run every trial with :func:`drivefx_core.trial.run_trial`, so a study folder is
the same whichever executor made it, and either may resume the other's study.
"""

from __future__ import annotations

from typing import Any

from drivefx_core.errors import ConfigError, did_you_mean
from drivefx_core.executors.local import Executor, LocalExecutor

EXECUTORS = ("local", "ray")


def _number(value: Any, what: str, *, zero: bool) -> float | None:
    """A CLI number (``"2"``, ``"0.25"``); one-line error otherwise."""
    if value is None:
        return None
    try:
        number = float(str(value).replace("_", "")) if isinstance(value, str) else float(value)
    except (TypeError, ValueError):
        number = float("nan")
    if isinstance(value, bool) or not (number >= 0 if zero else number > 0) or number == float("inf"):
        rule = "a number >= 0" if zero else "a positive number"
        raise ConfigError(f"{what} must be {rule}, got {value!r}.")
    return number


def make_executor(
    name: str = "local",
    *,
    address: str | None = None,
    cpus_per_trial: float | str | None = None,
    gpus_per_trial: float | str | None = None,
    progress: bool = False,
) -> Any:
    """The executor called ``name`` (``local`` or ``ray``); options other than ``name`` are Ray's.

    ``cpus_per_trial``/``gpus_per_trial`` may be strings (CLI values). Raises :class:`~drivefx_core.errors.DrivefxError` (one line) for an unknown name,
    Ray options given to the local executor, or ``ray`` without Ray installed;
    nothing is started here (a Ray cluster starts when the first trial is submitted).
    """
    key = str(name).strip().lower()
    if key not in EXECUTORS:
        raise ConfigError(
            f"unknown executor {name!r}.{did_you_mean(key, EXECUTORS)} Choose one of: "
            f"{', '.join(EXECUTORS)}."
        )
    if address is not None and not str(address).strip():
        raise ConfigError("--address must not be empty (e.g. auto, HOST:6379 or ray://HOST:10001).")
    if key == "local":
        given = [flag for flag, v in (("--address", address), ("--cpus-per-trial", cpus_per_trial),
                                      ("--gpus-per-trial", gpus_per_trial)) if v is not None]
        if given:
            raise ConfigError(
                f"{', '.join(given)} {'needs' if len(given) == 1 else 'need'} --executor ray "
                "(the local executor runs trials one after another in this process)."
            )
        return LocalExecutor()
    cpus_per_trial = _number(cpus_per_trial, "--cpus-per-trial", zero=False)
    gpus_per_trial = _number(gpus_per_trial, "--gpus-per-trial", zero=True)
    # imported here: the Ray executor is optional (the drivefx[ray] extra)
    from drivefx_core.executors.ray_executor import RayExecutor

    return RayExecutor(address=address, cpus_per_trial=cpus_per_trial,
                       gpus_per_trial=gpus_per_trial, progress=progress)


def resolve_executor(executor: Executor | str | None, progress: bool = False, jobs: int = 1,
              n_envs: int = 1) -> Executor:
    """The executor to use; the local one runs ``study.jobs`` trials at once (0 = auto)."""
    if isinstance(executor, str):
        executor = make_executor(executor, progress=progress)
    executor = executor or LocalExecutor()
    if type(executor) is LocalExecutor and jobs != 1:
        # imported here, not at the top: `python -m drivefx_core.executors.pool` runs that
        # module as __main__, which must not be in sys.modules already
        from drivefx_core.executors.pool import LocalPoolExecutor, resolve_jobs

        n = resolve_jobs("auto" if jobs == 0 else jobs, n_envs)
        if n > 1:
            return LocalPoolExecutor(n)
    return executor


__all__ = ["EXECUTORS", "Executor", "LocalExecutor", "make_executor", "resolve_executor"]
