"""Run a study's trials as Ray tasks (``drivefx compare --executor ray``); see docs/scaling.md.

One trial is one Ray core task that calls :func:`drivefx_core.trial.run_trial`, so
the trial folders are exactly those of a local run and resume the same way:

* resources: ``num_cpus`` = the trial's ``train.n_envs`` (or ``cpus_per_trial``),
  ``num_gpus`` = a share of the cluster's GPUs when it has any and ``ppo.device``
  is not ``cpu`` (or ``gpus_per_trial``); inside the task torch uses that many threads.
* a worker that dies (SIGKILL, OOM killer, lost node) is retried up to
  ``max_retries`` times; the retry resumes from the trial's last checkpoint, because
  the study folder is on storage every node sees. An exception in the trial is not
  retried: ``run_trial`` records it (``status.json`` failed, ``error.txt``) and the
  summary lists it, while the other trials go on.
* finished trials are skipped in the driver (no task, no cluster if all are done).
* Ctrl-C or SIGTERM/SIGHUP to the driver cancels the tasks (a ``KeyboardInterrupt`` in
  each: the trial is marked ``interrupted`` and checkpointed), kills what is left after
  ``STOP_GRACE_S`` seconds, and no trial stays ``running``. A worker that gets SIGTERM
  itself (Ray exits it with ``SystemExit``) records the same and is retried.
* while waiting, a rich live table shows each trial's state, steps and steps/s, read
  from the trial folders (``status.json``, ``progress.csv``): the board lives in
  :mod:`drivefx_core.executors.ray_board`, apart from the execution here.
"""

from __future__ import annotations

import contextlib
import math
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

# Load torch's flop counter (and with it triton's native library) before Ray and the
# simulator are in the process: loading libtriton later, next to a Ray driver that has
# run pygame envs, was seen to segfault (planning counts each arm's FLOPs).
import torch.utils.flop_counter  # noqa: F401, E402  isort: skip

from drivefx_core.errors import ConfigError, DrivefxError, error_line, first_line
from drivefx_core.executors.ray_board import ProgressBoard, TrialProgress, read_progress
from drivefx_core.interrupt import stop_on_signals
from drivefx_core.trial import (
    TrialResult,
    TrialSpec,
    finished_result,
    read_result,
    run_trial,
)
from drivefx_core.trialfolder import TrialFolder

RAY_EXTRA = "pip install 'drivefx[ray]'"
DEFAULT_MAX_RETRIES = 3
# seconds the trials get to record themselves interrupted before their workers are killed
STOP_GRACE_S = 5.0
# forwarded to every worker (runtime_env env_vars) when set in the driver
FORWARDED_ENV_VARS = ("PYTHONPATH", "TORCH_HOME", "HF_HOME", "XDG_CACHE_HOME")
FORWARDED_ENV_PREFIXES = ("DRIVEFX_",)


def import_ray() -> Any:
    """``import ray``, or a one-line :class:`DrivefxError` naming the ``drivefx[ray]`` extra."""
    try:
        import ray
    except ImportError as exc:
        raise DrivefxError(
            f"--executor ray needs Ray, which cannot be imported ({exc}); install the extra: "
            f"{RAY_EXTRA}"
        ) from None
    return ray


def worker_env(extra: Mapping[str, str] | None = None) -> dict[str, str]:
    """Environment variables every trial task gets (Ray ``runtime_env`` ``env_vars``).

    ``DRIVEFX_*`` (``DRIVEFX_PLUGINS``, ``DRIVEFX_WEIGHTS_DIR``...), ``PYTHONPATH`` and the
    model caches as the driver has them; ``SDL_VIDEODRIVER`` as the driver has it except
    unset or ``dummy`` (all-black frames) which become ``offscreen``; no progress bars;
    OpenMP threads that sleep instead of spinning (``OMP_WAIT_POLICY=PASSIVE``, unless set).
    """
    env = {k: v for k, v in os.environ.items() if k.startswith(FORWARDED_ENV_PREFIXES)}
    env.update({k: os.environ[k] for k in FORWARDED_ENV_VARS if k in os.environ})
    sdl = os.environ.get("SDL_VIDEODRIVER")
    env["SDL_VIDEODRIVER"] = "offscreen" if sdl in (None, "", "dummy") else sdl
    env["DRIVEFX_NO_PROGRESS"] = "1"
    for key, value in (("OMP_WAIT_POLICY", "PASSIVE"), ("GOMP_SPINCOUNT", "0")):  # see executors.pool
        env[key] = os.environ.get(key, value)
    env.update(extra or {})
    return env


def cpus_for(spec: TrialSpec, cpus_per_trial: float | None = None) -> float:
    """CPUs one trial asks Ray for: ``cpus_per_trial``, else its ``train.n_envs`` (at least 1)."""
    if cpus_per_trial is not None:
        return float(cpus_per_trial)
    return float(max(1, int(spec.config.get("train", {}).get("n_envs", 1))))


def gpu_share(total_gpus: float, total_cpus: float, cpus: float, trials: int) -> float:
    """An even share of the cluster's GPUs among the trials that can run at once (CPU-bound).

    ``0`` without GPUs; at most 1 GPU per trial; rounded down to 1/100 (Ray's granularity).
    """
    if total_gpus <= 0 or trials <= 0:
        return 0.0
    concurrent = max(1, min(trials, int(total_cpus // max(cpus, 1e-9)) or 1))
    share = min(1.0, total_gpus / concurrent)
    return max(0.01, math.floor(share * 100) / 100)


def shared_anchor(folder: str | os.PathLike) -> str:
    """The nearest existing folder at or above ``folder`` (absolute), as the driver sees it."""
    p = Path(folder).resolve()
    while not p.is_dir() and p != p.parent:
        p = p.parent
    return str(p)


def _run_trial_task(spec: dict[str, Any], threads: int, anchor: str | None = None) -> dict[str, Any]:
    """The body of one Ray task (runs on a worker): check storage, cap torch threads, run."""
    import torch

    if anchor and not os.path.isdir(anchor):
        import socket

        raise DrivefxError(
            f"{anchor!r} does not exist on Ray node {socket.gethostname()}: the study folder "
            "must be on storage every node mounts at the same path (docs/scaling.md)."
        )

    torch.set_num_threads(max(1, int(threads)))  # train.torch_threads, if set, still wins
    return asdict(run_trial(spec))


# -- the executor -------------------------------------------------------------------


class RayExecutor:
    """Run each trial as a Ray task (``Executor`` protocol of :mod:`drivefx_core.study`).

    :param address: a Ray cluster to join (``ray.init(address=...)``: ``auto``,
        ``HOST:6379``, ``ray://HOST:10001``); ``None`` starts a local cluster with
        ``num_cpus`` (default ``os.cpu_count()``) CPUs. If Ray is already initialised
        in this process, that cluster is used as is (and left running).
    :param cpus_per_trial: CPUs per trial (default: its ``train.n_envs``).
    :param gpus_per_trial: GPUs per trial, fractions allowed (default: an even share
        of the cluster's GPUs when it has some and ``ppo.device`` is not ``cpu``).
    :param max_retries: how often Ray reruns a trial whose worker died.
    :param progress: a live table of the running trials (on a terminal only).
    :param ship_code: send this ``drivefx_core``/``drivefx_plugins`` to the workers
        (job ``runtime_env`` ``py_modules``); default: when ``address`` is given. drivefx
        and its dependencies must still be installed on every node (entry points, torch...).
        Only when this executor calls ``ray.init``.
    :param runtime_env: extra Ray ``runtime_env`` keys for ``ray.init`` (e.g. ``working_dir``,
        ``pip``; only when this executor calls it); its ``env_vars`` also go to every task,
        added to :func:`worker_env`.
    :param poll_s: seconds between two polls of the trial folders.
    """

    def __init__(
        self,
        address: str | None = None,
        *,
        num_cpus: int | None = None,
        cpus_per_trial: float | None = None,
        gpus_per_trial: float | None = None,
        max_retries: int = DEFAULT_MAX_RETRIES,
        progress: bool = False,
        console: Any = None,
        ship_code: bool | None = None,
        runtime_env: Mapping[str, Any] | None = None,
        poll_s: float = 1.0,
    ) -> None:
        if cpus_per_trial is not None and not (cpus_per_trial > 0):
            raise ConfigError(f"--cpus-per-trial must be a positive number, got {cpus_per_trial!r}.")
        if gpus_per_trial is not None and (gpus_per_trial < 0 or
                                           (gpus_per_trial > 1 and gpus_per_trial != int(gpus_per_trial))):
            raise ConfigError(
                "--gpus-per-trial must be 0, a fraction in (0, 1] or a whole number, "
                f"got {gpus_per_trial!r}."
            )
        if max_retries < 0:
            raise ConfigError(f"max_retries must be >= 0, got {max_retries!r}.")
        import_ray()  # fail now, before planning or training, if Ray is missing
        self.address = address
        self.num_cpus = num_cpus
        self.cpus_per_trial = cpus_per_trial
        self.gpus_per_trial = gpus_per_trial
        self.max_retries = int(max_retries)
        self.progress = progress
        self.console = console
        self.ship_code = address is not None if ship_code is None else ship_code
        self.runtime_env = dict(runtime_env or {})
        self.poll_s = poll_s
        self.board: ProgressBoard | None = None

    # -- cluster
    def _connect(self, ray: Any) -> bool:
        """Join or start a cluster; ``True`` if this call started it (so ``run`` shuts it down)."""
        if ray.is_initialized():
            return False
        try:
            if self.address:
                ray.init(address=self.address, runtime_env=self.job_runtime_env(),
                         logging_level="warning")
            else:
                # Ray starts workers at nice 15: on a shared machine the trials then get almost
                # no CPU (measured in docs/performance.md); a local study runs at our priority
                os.environ.setdefault("RAY_worker_niceness", "0")
                ray.init(num_cpus=self.num_cpus or os.cpu_count() or 1, include_dashboard=False,
                         runtime_env=self.job_runtime_env(), logging_level="warning")
        except Exception as exc:
            where = f"connect to the Ray cluster at {self.address!r}" if self.address else \
                "start a local Ray cluster"
            first = first_line(exc)
            raise DrivefxError(f"cannot {where}: {type(exc).__name__}: {first}") from None
        return True

    def job_runtime_env(self) -> dict[str, Any] | None:
        """The ``runtime_env`` of ``ray.init`` (only when this executor initialises Ray).

        Local folders (``py_modules``, ``working_dir``) can only be uploaded at the job
        level: with ``ship_code`` this drivefx's ``drivefx_core``/``drivefx_plugins``.
        """
        env = {k: v for k, v in self.runtime_env.items() if k != "env_vars"}
        if self.ship_code and "py_modules" not in env:
            import importlib.util

            mods = []
            for name in ("drivefx_core", "drivefx_plugins"):
                # located, not imported: core never imports drivefx_plugins
                spec = importlib.util.find_spec(name)
                if spec is not None and spec.submodule_search_locations:
                    mods += [str(p) for p in list(spec.submodule_search_locations)[:1]]
            env["py_modules"] = mods
        return env or None

    def task_runtime_env(self) -> dict[str, Any]:
        """The ``runtime_env`` of each trial task: :func:`worker_env` (merged into the job's)."""
        return {"env_vars": worker_env(self.runtime_env.get("env_vars"))}

    def _resources(self, ray: Any, specs: Sequence[TrialSpec], started: bool) -> list[tuple[float, float]]:
        res = ray.cluster_resources()
        total_cpus, total_gpus = float(res.get("CPU", 0)), float(res.get("GPU", 0))
        out = []
        for spec in specs:
            cpus = cpus_for(spec, self.cpus_per_trial)
            if self.gpus_per_trial is not None:
                gpus = float(self.gpus_per_trial)
            elif str(spec.config.get("ppo", {}).get("device", "auto")) == "cpu":
                gpus = 0.0
            else:
                gpus = gpu_share(total_gpus, total_cpus, cpus, len(specs))
            out.append((cpus, gpus))
        if started:  # our own local cluster cannot grow: refuse what can never be scheduled
            need_c = max(c for c, _ in out)
            need_g = max(g for _, g in out)
            if need_c > total_cpus:
                raise ConfigError(
                    f"a trial needs {need_c:g} CPU(s) (train.n_envs or --cpus-per-trial) but the "
                    f"local Ray cluster has {total_cpus:g}; lower --cpus-per-trial."
                )
            if need_g > total_gpus:
                raise ConfigError(
                    f"a trial needs {need_g:g} GPU(s) but the local Ray cluster has {total_gpus:g}; "
                    "lower --gpus-per-trial."
                )
        return out

    # -- results
    def _failed(self, spec: TrialSpec, error: str, detail: str) -> TrialResult:
        """A trial whose task ended without a result: record it in its folder, if it has one."""
        folder = Path(spec.out)
        TrialFolder(folder).record_failed(error, detail)
        res = read_result(folder, spec.label, spec.extractor, spec.seed)
        res.out, res.state, res.error = spec.out, "failed", error
        return res

    def _collect(self, ray: Any, ref: Any, spec: TrialSpec) -> TrialResult:
        try:
            res = TrialResult(**ray.get(ref))
        except ray.exceptions.RayTaskError as exc:  # raised inside the trial, outside run_trial's net
            cause = getattr(exc, "cause", None) or exc
            msg = error_line(cause)
            return self._failed(spec, msg, str(exc))
        except ray.exceptions.RayError as exc:  # worker or node lost more than max_retries times
            text = str(exc).strip()
            first = first_line(exc)
            msg = (f"Ray lost the trial's worker {self.max_retries + 1} time(s) ({type(exc).__name__}"
                   f"{': ' + first[:200] if first else ''}); rerun to resume from its last checkpoint")
            return self._failed(spec, msg, text)
        res.out = spec.out  # the driver's path (the task got an absolute one)
        return res

    def _live(self) -> Any:
        """A rich ``Live`` for the board, or ``None`` (not asked for, not a terminal)."""
        if not self.progress or os.environ.get("DRIVEFX_NO_PROGRESS", "") not in ("", "0"):
            return None
        from rich.console import Console
        from rich.live import Live

        console = self.console or Console()
        if not console.is_terminal:
            return None
        return Live(self.board.table(), console=console, refresh_per_second=2, transient=False)

    # -- Executor protocol
    def run(
        self, specs: Sequence[TrialSpec], on_result: Callable[[TrialResult], None] | None = None
    ) -> list[TrialResult]:
        ray = import_ray()
        results: list[TrialResult | None] = [None] * len(specs)
        self.board = board = ProgressBoard(specs)
        todo = []
        for i, spec in enumerate(specs):
            res = finished_result(spec)  # what run_trial would do, without a task
            if res is None:
                todo.append(i)
                continue
            results[i] = res
            board.finish(i, res)
            if on_result is not None:
                on_result(res)
        if not todo:
            return [r for r in results if r is not None]
        started = self._connect(ray)
        refs: dict[Any, int] = {}
        # ray.init replaced the driver's SIGTERM handler with sys.exit: ours again, so
        # SIGTERM stops the trials like Ctrl-C (drivefx_core.interrupt)
        stop = stop_on_signals(force=True)
        stop.__enter__()
        try:
            resources = self._resources(ray, [specs[i] for i in todo], started)
            task = ray.remote(max_calls=1)(_run_trial_task)  # a fresh process per trial
            runtime_env = self.task_runtime_env()
            for i, (cpus, gpus) in zip(todo, resources, strict=True):
                spec = replace(specs[i], out=str(Path(specs[i].out).resolve()), progress=False)
                ref = task.options(
                    num_cpus=cpus, num_gpus=gpus, max_retries=self.max_retries,
                    retry_exceptions=False, runtime_env=runtime_env,
                    name=f"drivefx trial {spec.label} seed {spec.seed}",
                ).remote(spec.to_dict(), max(1, int(cpus)), shared_anchor(spec.out))
                refs[ref] = i
            live = self._live()
            with live if live is not None else contextlib.nullcontext():
                while refs:
                    ready, _ = ray.wait(list(refs), num_returns=1, timeout=self.poll_s)
                    for ref in ready:
                        i = refs.pop(ref)
                        res = self._collect(ray, ref, specs[i])
                        results[i] = res
                        board.finish(i, res)
                        if on_result is not None:
                            on_result(res)
                    board.poll()
                    if live is not None:
                        live.update(board.table())
        except BaseException:
            self._stop(ray, refs, specs)  # interrupted: stop the trials (they resume on a rerun)
            raise
        finally:
            with contextlib.suppress(Exception):
                stop.__exit__(None, None, None)
            if started:
                ray.shutdown()
        return [r for r in results if r is not None]

    def _stop(self, ray: Any, refs: Mapping[Any, int], specs: Sequence[TrialSpec]) -> None:
        """Stop running trials: a KeyboardInterrupt in each task first (the trial records
        ``interrupted`` and a checkpoint), then, after ``STOP_GRACE_S``, kill what is left
        and mark those trials ``interrupted`` from here, so none stays ``running``."""
        for ref in refs:
            with contextlib.suppress(Exception):
                ray.cancel(ref, force=False)
        pending = list(refs)
        with contextlib.suppress(BaseException):  # a second Ctrl-C: go straight to the kill
            _, pending = ray.wait(pending, num_returns=len(pending), timeout=STOP_GRACE_S)
        for ref in pending:
            with contextlib.suppress(Exception):
                ray.cancel(ref, force=True)
        for i in refs.values():
            TrialFolder(specs[i].out).record_interrupted("stopped (the Ray task was cancelled)")


__all__ = [
    "RAY_EXTRA",
    "ProgressBoard",
    "RayExecutor",
    "TrialProgress",
    "cpus_for",
    "gpu_share",
    "import_ray",
    "read_progress",
    "shared_anchor",
    "worker_env",
]
