"""One trial: train PPO with one extractor and one seed, evaluate it, write its folder.

:func:`run_trial` is self-contained (a :class:`TrialSpec` of plain data in, a
:class:`TrialResult` of plain data out), so an executor may run it in another
process or on another machine and get the same folder::

    <trial>/config.json      resolved config, extractor kwargs, seeds, fingerprint, notices
    <trial>/versions.json    python, torch, SB3, highway-env, gymnasium, drivefx, plugins
    <trial>/command.txt      the command line of every attempt, one per line
    <trial>/status.json      state running|done|failed|interrupted, error, timings, attempts
    <trial>/progress.csv     SB3 logger (CSV); TensorBoard events next to it
    <trial>/eval_curve.csv   evaluation vs steps: untrained (step 0), periodic, final
    <trial>/checkpoints/     step_<N>.zip (+ .json meta), written atomically
    <trial>/model.zip        the final model
    <trial>/evaluation.json  final evaluation (evaluation.Evaluation.to_dict())
    <trial>/evaluation_untrained.json  the same races with the step-0 network (drivefx_core.baselines)
    <trial>/error.txt        traceback of the last failure, if any

Resume: a trial whose ``status.json`` says ``done`` and that has
``evaluation.json`` is skipped. Any other trial restarts from its newest
checkpoint (``PPO.load`` + ``learn(reset_num_timesteps=False)`` up to the
target steps), or from scratch if it has none. A trial folder made with other
settings (a different fingerprint) is refused, never overwritten.
"""

from __future__ import annotations

import contextlib
import csv
import io
import os
import re
import time
import traceback
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from stable_baselines3.common.callbacks import BaseCallback, CallbackList

from drivefx_core.allocator import apply_allocator
from drivefx_core.baselines import evaluate_untrained
from drivefx_core.castcache import RolloutCastCache
from drivefx_core.config import TRAIN_SEED_STRIDE, Config, check_device, fingerprint_settings
from drivefx_core.diagnostics import LearningDiagnostics
from drivefx_core.errors import (
    ConfigError,
    DiskFullError,
    DrivefxError,
    disk_full_cause,
    disk_full_message,
    error_line,
)
from drivefx_core.evaluation import Evaluation, env_options, eval_seeds, evaluate
from drivefx_core.extractor import (
    DrivefxExtractor,
    calibrate_norm,
    loading_saved_model,
    policy_kwargs,
)
from drivefx_core.interrupt import Interrupted, stop_on_signals
from drivefx_core.interrupt import describe as describe_interrupt
from drivefx_core.interrupt import received as received_signal
from drivefx_core.model.norm import LEGACY_NORM
from drivefx_core.progress import RichProgressCallback, evaluating, progress_enabled
from drivefx_core.provenance import (
    atomic_save_model,
    atomic_write_json,
    atomic_write_text,
    fingerprint,
    format_command,
    now_iso,
    read_csv,
    read_json,
    refuse_other_settings,
    versions,
)
from drivefx_core.scenarios import make_env, make_vec_env
from drivefx_core.trialfolder import (  # noqa: F401  (the file names: re-exported for older imports)
    CHECKPOINT_DIR,
    COMMAND_FILE,
    CONFIG_FILE,
    DIAGNOSTICS_FILE,
    DIAGNOSTICS_LAYERS_FILE,
    ERROR_FILE,
    EVAL_CURVE_FILE,
    EVALUATION_FILE,
    MODEL_FILE,
    PROGRESS_BEFORE_FILE,
    PROGRESS_FILE,
    STATUS_FILE,
    UNTRAINED_FILE,
    VERSIONS_FILE,
    TrialFolder,
    check_trial,
    move_aside,
    rebuilt_status,
    sha256_file,
    usable_status,
)

FORMAT_VERSION = 1
# eval_curve.csv rows a resume keeps (up to the checkpoint); "final" is written again
CURVE_KEPT = ("untrained", "periodic")
_CKPT_RE = re.compile(r"^step_(\d+)\.zip$")


def train_env_seed(seed: int) -> int:
    """Seed of training env 0 of trial ``seed`` (env ``i`` gets this + ``i``)."""
    return TRAIN_SEED_STRIDE * int(seed)


def arm_label(extractor: str, pretrained: bool = False) -> str:
    """``resnet18`` or ``resnet18 (pretrained)``: one row of a summary."""
    return f"{extractor} (pretrained)" if pretrained else extractor


def arm_folder(extractor: str, pretrained: bool = False) -> str:
    """Folder name of an arm (``timm/resnet10t`` -> ``timm__resnet10t``)."""
    slug = extractor.replace("/", "__")
    return f"{slug}-pretrained" if pretrained else slug


@dataclass(frozen=True)
class TrialSpec:
    """Everything a trial needs, as plain (picklable, JSON-able) data.

    :param extractor: registered extractor name.
    :param extractor_kwargs: ``policy_kwargs(extractor, **these)`` (net_arch apart).
    :param seed: trial seed in [0, 999]: PPO/torch seed; training envs ``1000 * seed + i``.
    :param out: the trial folder.
    :param config: the *resolved* :class:`~drivefx_core.config.Config` as a dict.
    :param label: summary row name (``resnet18 (pretrained)``).
    :param notices: what resolution changed (e.g. a reduced n_steps), saved in config.json.
    :param command: the command line that asked for it.
    :param progress: draw a rich progress bar (only on a terminal).
    :param description: progress bar text.
    :param speed_decision: how the arm's ``"auto"`` speed options became the concrete
        values in ``extractor_kwargs`` (:func:`drivefx_core.speed.resolve_auto_options`),
        or None when none was ``"auto"``. Recorded in config.json; the fingerprint
        covers the concrete values.
    """

    extractor: str
    extractor_kwargs: Mapping[str, Any]
    seed: int
    out: str
    config: Mapping[str, Any]
    label: str = ""
    notices: tuple[str, ...] = ()
    command: tuple[str, ...] = ()
    progress: bool = False
    description: str = ""
    speed_decision: Mapping[str, Any] | None = None

    @property
    def pretrained(self) -> bool:
        return bool(self.extractor_kwargs.get("pretrained") or self.extractor_kwargs.get("weights"))

    def settings(self) -> dict[str, Any]:
        """What the fingerprint covers: extractor, its kwargs, seed, result-relevant config.

        ``norm="freeze"`` is left out of the kwargs: trials before drivefx wrote ``norm``
        into BatchNorm arms' settings ran ``freeze`` (the default then) and recorded
        nothing, so a ``freeze`` trial keeps the fingerprint it always had.
        """
        kwargs = dict(self.extractor_kwargs)
        if kwargs.get("norm") == LEGACY_NORM:
            del kwargs["norm"]
        return {
            "extractor": self.extractor,
            "extractor_kwargs": kwargs,
            "seed": int(self.seed),
            "config": fingerprint_settings(Config.from_dict(self.config)),
        }

    @property
    def fingerprint(self) -> str:
        return fingerprint(self.settings())

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["extractor_kwargs"] = dict(self.extractor_kwargs)
        d["config"] = dict(self.config)
        d["notices"] = list(self.notices)
        d["command"] = list(self.command)
        d["speed_decision"] = dict(self.speed_decision) if self.speed_decision else None
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> TrialSpec:
        d = dict(d)
        d["notices"] = tuple(d.get("notices", ()))
        d["command"] = tuple(d.get("command", ()))
        return cls(**d)


@dataclass
class TrialResult:
    """What :func:`run_trial` returns (also readable back from a folder: :func:`read_result`)."""

    label: str
    extractor: str
    seed: int
    out: str
    state: str  # done | failed | interrupted | running (a folder whose trial never finished)
    skipped: bool = False  # was already done: nothing trained
    resumed_from: int | None = None
    timesteps: int | None = None
    train_seconds: float | None = None
    evaluation: dict[str, Any] | None = field(default=None)  # Evaluation aggregates
    error: str | None = None
    note: str | None = None  # what this run did besides training: re-evaluated, repaired


    @property
    def done(self) -> bool:
        return self.state == "done"


# -- folder helpers ----------------------------------------------------------


def is_done(folder: str | os.PathLike) -> bool:
    """A finished, verified trial: ``status.json`` says done, ``evaluation.json`` is
    readable and ``model.zip`` is intact (checksums; :mod:`drivefx_core.integrity`)."""
    return check_trial(folder).done


def finished_result(spec: TrialSpec) -> TrialResult | None:
    """The recorded result of a trial that is already done (``skipped``), else ``None``.

    What :func:`run_trial` returns for a finished trial, without starting anything:
    executors ask before they start a process or a Ray task for a trial.
    """
    if not is_done(spec.out):
        return None
    res = read_result(spec.out, spec.label, spec.extractor, spec.seed)
    res.skipped = True
    return res


def read_result(folder: str | os.PathLike, label: str = "", extractor: str = "", seed: int = -1,
                *, model: bool = True) -> TrialResult:
    """The result recorded in a trial folder (``state`` ``missing`` if it has none,
    ``damaged`` if it finished once and a file of it is damaged now).

    ``model=False``: done on its evaluation alone, ``model.zip`` unchecked (an exported study).
    """
    folder = Path(folder)
    check = check_trial(folder, model=model)
    status = check.status or {}
    cfg = read_json(folder / CONFIG_FILE)
    cfg = cfg if isinstance(cfg, dict) else {}
    agg = Evaluation.from_dict(check.evaluation).aggregates() if check.done else None
    state = status.get("state", "missing") if status else "missing"
    error = status.get("error")
    if check.damaged:
        state, error = "damaged", f"{check.describe()}; rerun the same command to {check.plan_text()}"
    ev = check.evaluation or {}
    return TrialResult(
        label=cfg.get("label", ev.get("label", label)),
        extractor=cfg.get("extractor", ev.get("extractor", extractor)),
        seed=cfg.get("seed", ev.get("seed", seed)),
        out=str(folder),
        state=state,
        resumed_from=status.get("resumed_from"),
        timesteps=status.get("timesteps"),
        train_seconds=status.get("train_seconds", ev.get("train_seconds")),
        evaluation=agg,
        error=error,
        note=status.get("note"),
    )


def _check_parent_folders(out: Path) -> None:
    """A file where a folder above the trial folder should be (a study's arm folder, say)."""
    above = next((p for p in out.parents if p.exists()), None)
    if above is not None and not above.is_dir():
        raise ConfigError(
            f"{str(above)!r} is a file, where the folder of trial {str(out)!r} should be; move the "
            "file away and rerun the same command."
        )


def check_trial_folder(spec: TrialSpec) -> None:
    """Refuse a folder that holds a different trial (other settings or not a trial)."""
    out = Path(spec.out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"trial folder {str(out)!r} is a file; pass a folder path with --out.")
    _check_parent_folders(out)
    if (out / "study.json").exists():
        raise ConfigError(
            f"{str(out)!r} is a study folder (it has study.json); give the trial its own --out folder."
        )
    old = read_json(out / CONFIG_FILE)
    if not isinstance(old, dict) or "fingerprint" not in old:
        if not (out.is_dir() and any(not p.name.startswith(".") for p in out.iterdir())):
            return
        if not any((out / n).exists() for n in (CONFIG_FILE, STATUS_FILE, EVALUATION_FILE, MODEL_FILE,
                                                 CHECKPOINT_DIR)):
            raise ConfigError(
                f"{str(out)!r} is not empty and holds no drivefx trial (no readable config.json); "
                "use a new or empty --out folder."
            )
        # config.json is damaged: the other files record the fingerprint too; when they
        # agree with this trial, run_trial writes config.json again
        witnesses = {n: (read_json(out / n) or {}) for n in (STATUS_FILE, EVALUATION_FILE)}
        prints = {n: w.get("fingerprint") for n, w in witnesses.items()
                  if isinstance(w, dict) and w.get("fingerprint")}
        if prints and all(f == spec.fingerprint for f in prints.values()):
            return
        why = "missing" if not (out / CONFIG_FILE).exists() else "unreadable"
        if prints:
            raise ConfigError(
                f"{str(out)!r} holds a trial with other settings ({CONFIG_FILE} is {why}; "
                f"{' and '.join(prints)} record another fingerprint); rerun with the same settings "
                "to resume it, or use another --out folder."
            )
        if (out / CHECKPOINT_DIR).exists() and not (out / STATUS_FILE).exists() \
                and not (out / EVALUATION_FILE).exists():
            return  # only checkpoints left: resuming from them is all that can be done
        raise ConfigError(
            f"{str(out)!r}: {CONFIG_FILE} is {why} and no other file of the trial records its "
            f"settings ({STATUS_FILE}, {EVALUATION_FILE} are unreadable too); restore {CONFIG_FILE} "
            "from a backup, or move the folder aside to train this trial again."
        )
    if old.get("fingerprint") != spec.fingerprint:
        refuse_other_settings(
            f"{str(out)!r} already holds a trial", old.get("settings", {}), spec.settings(),
            "rerun with the same settings to resume it, or use another --out folder.",
        )


def checkpoints(folder: str | os.PathLike) -> list[tuple[int, Path]]:
    """``(timesteps, path)`` of the trial's checkpoints, newest first."""
    d = Path(folder) / CHECKPOINT_DIR
    if not d.is_dir():
        return []
    out = []
    for p in d.iterdir():
        m = _CKPT_RE.match(p.name)
        if m:
            out.append((int(m.group(1)), p))
    return sorted(out, reverse=True)


def _write_csv(path: Path, fields: Sequence[str], rows: Sequence[Mapping[str, Any]]) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(fields), extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: r.get(k, "") for k in fields})
    atomic_write_text(path, buf.getvalue())


def _union(*field_lists: Sequence[str]) -> list[str]:
    out: list[str] = []
    for fl in field_lists:
        out += [f for f in fl if f not in out]
    return out


def _step_of(row: Mapping[str, str], key: str) -> float:
    try:
        return float(row.get(key) or "nan")
    except ValueError:
        return float("nan")


# -- callbacks ---------------------------------------------------------------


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

    def __init__(self, trial: _TrialRun, freq: int, keep: int, clock: Clock) -> None:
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

    def __init__(self, trial: _TrialRun, env: Any, freq: int, seeds: list[int], deterministic: bool, clock: Clock) -> None:
        super().__init__()
        self.trial, self.env, self.freq, self.seeds = trial, env, freq, seeds
        self.deterministic, self.clock = deterministic, clock

    def _on_training_start(self) -> None:
        # count from the last evaluation on record, not from the resume step: a run
        # stopped between a checkpoint and the evaluation at the same step does that
        # evaluation when it resumes, as an uninterrupted run would have
        done = [_step_of(r, "timesteps") for r in self.trial.curve if r.get("kind") == "periodic"]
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


# -- the run -----------------------------------------------------------------


class _TrialRun:
    CURVE_FIELDS = [
        "timesteps", "kind", "episodes", "mean_return", "std_return", "mean_survival_s",
        "mean_steps", "crash_rate", "off_road_rate", "time_limit_rate", "train_seconds",
    ]

    def __init__(self, spec: TrialSpec, *, reevaluate: bool = False, note: str | None = None) -> None:
        self.spec = spec
        self.reevaluate = reevaluate  # model.zip is intact, evaluation.json was damaged
        self.note = note
        self.out = Path(spec.out)
        self.cfg = Config.from_dict(spec.config)
        self.scenario = self.cfg.env.scenario
        self.status: dict[str, Any] = usable_status(read_json(self.out / STATUS_FILE))
        self.curve: list[dict[str, Any]] = []
        self.clock: Clock | None = None
        self.checkpointer: AtomicCheckpoint | None = None  # the checkpoint callback while training
        # what run() opens and close() closes
        self.vec_env: Any = None
        self.eval_env: Any = None
        self.progress: RichProgressCallback | None = None
        self.logger: Any = None

    # -- files
    def write_status(self, **changes: Any) -> None:
        self.status.update(changes, updated=now_iso())
        TrialFolder(self.out).write_status(self.status)

    def add_curve_row(self, timesteps: int, ev: Evaluation, kind: str, train_seconds: float | None = None) -> None:
        row = {"timesteps": int(timesteps), "kind": kind, **ev.aggregates()}
        if train_seconds is None and self.clock is not None:
            train_seconds = self.clock.train_seconds()
        row["train_seconds"] = "" if train_seconds is None else round(train_seconds, 3)
        self.curve.append(row)
        _write_csv(self.out / EVAL_CURVE_FILE, self.CURVE_FIELDS, self.curve)

    def save_checkpoint(self, model: Any, train_seconds: float, keep: int) -> None:
        d = self.out / CHECKPOINT_DIR
        if d.exists() and not d.is_dir():  # a file in its place: kept in damaged/, not lost
            move_aside(self.out, CHECKPOINT_DIR)
        d.mkdir(exist_ok=True)
        n = int(model.num_timesteps)
        path = d / f"step_{n:09d}.zip"
        atomic_save_model(model, path)
        atomic_write_json(path.with_suffix(".json"), {"timesteps": n, "train_seconds": train_seconds,
                                                      "saved": now_iso()})
        for _, old in checkpoints(self.out)[keep:]:
            with contextlib.suppress(OSError):
                old.unlink()
                old.with_suffix(".json").unlink()
        self.write_status(timesteps=n, checkpoint=str(path.relative_to(self.out)),
                          train_seconds=round(train_seconds, 3))

    def record_interruption(self, exc: BaseException) -> None:
        """Mark the trial ``interrupted`` (with a checkpoint at the last update when quick)."""
        why = describe_interrupt(exc)
        saved = None
        checkpointer = self.checkpointer
        if checkpointer is not None and self.status.get("phase") == "training":
            try:
                saved = checkpointer.interrupt_checkpoint()
            except BaseException:  # noqa: BLE001 - a second stop or a full disk: keep the older ones
                saved = None
        where = f" at step {saved:,} (checkpoint at that step)" if saved else (
            f" while {self.status.get('phase')}" if self.status.get("phase") else "")
        with contextlib.suppress(BaseException):
            self.write_status(state="interrupted", finished=now_iso(),
                              error=f"stopped by {why}{where}; rerun the same command to resume")

    def write_static_files(self, *, command: bool = True) -> None:
        spec, cfg = self.spec, self.cfg
        seeds = {
            "trial": spec.seed,
            "ppo": spec.seed,
            "train_envs": [train_env_seed(spec.seed) + i for i in range(cfg.train.n_envs)],
            "eval": eval_seeds(cfg.eval.episodes, cfg.eval.first_seed),
            "periodic_eval": eval_seeds(cfg.eval.periodic_episodes, cfg.eval.first_seed),
        }
        TrialFolder(self.out).write_config(
            {
                "format": FORMAT_VERSION,
                "label": spec.label or spec.extractor,
                "extractor": spec.extractor,
                "extractor_kwargs": dict(spec.extractor_kwargs),
                "pretrained": spec.pretrained,
                "seed": spec.seed,
                "scenario": self.scenario,
                "steps": cfg.train.steps,
                "seeds": seeds,
                "policy_kwargs": {
                    "features_extractor_class": f"{DrivefxExtractor.__module__}.{DrivefxExtractor.__qualname__}",
                    "features_extractor_kwargs": {"extractor": spec.extractor, **dict(spec.extractor_kwargs)},
                    "net_arch": cfg.net_arch(),
                },
                "notices": list(spec.notices),
                "speed_decision": dict(spec.speed_decision) if spec.speed_decision else None,
                "fingerprint": spec.fingerprint,
                "settings": spec.settings(),
                "config": cfg.to_dict(),
            },
        )
        if not command:  # a repair: the versions and command lines of the run that made it stay
            return
        atomic_write_json(self.out / VERSIONS_FILE, versions())
        line = format_command(spec.command) if spec.command else "(python API)"
        prev = ""
        with contextlib.suppress(OSError):
            prev = (self.out / COMMAND_FILE).read_text(encoding="utf-8", errors="replace")
        atomic_write_text(self.out / COMMAND_FILE, prev + f"{now_iso()}  {line}\n")

    def evaluate_untrained(self, model: Any, eval_env: Any) -> None:
        """Evaluate the network before learning: evaluation_untrained.json and the curve's step 0."""
        t0 = time.perf_counter()
        self.write_status(phase="evaluating untrained")
        with self.progress_bar().evaluating("untrained", self.cfg.eval.episodes) as on_episode:
            record = evaluate_untrained(model, self.out, self.spec.config, eval_env, on_episode)
        self.add_curve_row(0, Evaluation.from_dict(record), "untrained", 0.0)
        self.write_status(untrained_eval_seconds=round(time.perf_counter() - t0, 3))

    # -- logs on resume
    def prepare_logs(self, resumed_from: int | None) -> None:
        progress, before = self.out / PROGRESS_FILE, self.out / PROGRESS_BEFORE_FILE
        curve_fields, curve = read_csv(self.out / EVAL_CURVE_FILE)
        if resumed_from is None:
            for p in [progress, before, self.out / EVAL_CURVE_FILE, *self.out.glob("events.out.tfevents.*")]:
                with contextlib.suppress(OSError):
                    p.unlink()
            self.curve = []
            return
        # keep what was logged up to the checkpoint; the steps after it are trained again
        f1, r1 = read_csv(before)
        f2, r2 = read_csv(progress)
        rows = [r for r in r1 + r2 if _step_of(r, "time/total_timesteps") <= resumed_from]
        fields = _union(f1, f2)
        if fields:
            _write_csv(before, fields, rows)
        with contextlib.suppress(OSError):
            progress.unlink()
        self.curve = [r for r in curve if r.get("kind") in CURVE_KEPT and _step_of(r, "timesteps") <= resumed_from]
        if curve_fields:
            _write_csv(self.out / EVAL_CURVE_FILE, self.CURVE_FIELDS, self.curve)

    def merge_logs(self) -> None:
        progress, before = self.out / PROGRESS_FILE, self.out / PROGRESS_BEFORE_FILE
        if not before.exists():
            return
        f1, r1 = read_csv(before)
        f2, r2 = read_csv(progress)
        _write_csv(progress, _union(f1, f2), r1 + r2)
        before.unlink()

    # -- model
    def build_or_load(self, vec_env: Any) -> tuple[Any, int | None, float]:
        """A new PPO, or the newest readable checkpoint; (model, resumed_from, train_seconds)."""
        from stable_baselines3 import PPO
        from stable_baselines3.common.utils import set_random_seed

        spec, cfg = self.spec, self.cfg
        env_seed = train_env_seed(spec.seed)
        for _steps, path in checkpoints(self.out):
            try:
                with loading_saved_model():
                    model = PPO.load(path, env=vec_env, device=cfg.ppo.device)
            except Exception:  # an unreadable checkpoint: try the one before
                continue
            meta = read_json(path.with_suffix(".json")) or {}
            # fresh envs: learn() must reset them instead of reusing the saved last observation
            model._last_obs = None
            set_random_seed(spec.seed + int(model.num_timesteps))
            vec_env.seed(env_seed)
            return model, int(model.num_timesteps), float(meta.get("train_seconds", 0.0))
        set_random_seed(spec.seed)
        pk = policy_kwargs(spec.extractor, net_arch=cfg.net_arch(), device=cfg.ppo.device,
                           obs_shape=vec_env.observation_space.shape, **dict(spec.extractor_kwargs))
        if cfg.policy.log_std_init != 0.0:  # SB3's default otherwise: keep its saved kwargs as they were
            pk["log_std_init"] = cfg.policy.log_std_init
        model = PPO("CnnPolicy", vec_env, policy_kwargs=pk, seed=spec.seed, verbose=0, **cfg.ppo_kwargs())
        vec_env.seed(env_seed)  # PPO(seed=...) re-seeded the envs with seed + i
        # norm=calibrate: BatchNorm statistics from this scenario's frames, after ortho_init
        # (own env and RNG: the training envs and the global RNGs are untouched)
        calibrate_norm(model, scenario=self.scenario, seed=spec.seed,
                       **env_options(cfg.env.stack_size, cfg.env.config))
        return model, None, 0.0

    def run(self) -> TrialResult:
        """The life of an attempt: start, train (or reload the trained model), evaluate, record."""
        self.start()
        t_start = time.perf_counter()
        try:
            self.eval_env = make_env(self.scenario, **env_options(self.cfg.env.stack_size, self.cfg.env.config))
            model, train_seconds = self.reload_trained() if self.status["trained"] else self.train()
            return self.evaluate_final(model, train_seconds, t_start)
        except BaseException as exc:
            return self.record_failure(exc)
        finally:
            self.close()

    # -- the steps of run()
    def start(self) -> None:
        """Check the device, write the static files and a fresh ``running`` status."""
        spec, cfg = self.spec, self.cfg
        check_device(cfg.ppo.device)  # on the machine that trains: no silent CPU fallback
        self.out.mkdir(parents=True, exist_ok=True)
        self.write_static_files()
        prev = self.status
        self.status = {
            "format": FORMAT_VERSION,
            "state": "running",
            "phase": "starting",
            "label": spec.label or spec.extractor,
            "extractor": spec.extractor,
            "seed": spec.seed,
            "fingerprint": spec.fingerprint,
            "target_steps": cfg.train.steps,
            "attempts": int(prev.get("attempts", 0)) + 1,
            "pid": os.getpid(),
            "created": prev.get("created", now_iso()),
            "started": now_iso(),
            "finished": None,
            "timesteps": prev.get("timesteps", 0),
            "resumed_from": None,
            "trained": (bool(prev.get("trained")) or self.reevaluate) and (self.out / MODEL_FILE).is_file(),
            "train_seconds": prev.get("train_seconds"),
            "eval_seconds": None,
            "error": None,
            "note": self.note,
        }
        self.write_status()
        if cfg.train.torch_threads:
            import torch

            torch.set_num_threads(cfg.train.torch_threads)
        # before the model's first allocation, so every activation map is reused
        apply_allocator(cfg.train.allocator)

    def reload_trained(self) -> tuple[Any, float]:
        """Killed while evaluating, or evaluation.json damaged: the final model is there."""
        from stable_baselines3 import PPO

        if self.note is None:
            self.note = "re-evaluated from model.zip (training had finished before the stop)"
        with loading_saved_model():
            model = PPO.load(self.out / MODEL_FILE, device=self.cfg.ppo.device)
        self.curve = read_csv(self.out / EVAL_CURVE_FILE)[1]
        self.curve = [r for r in self.curve if r.get("kind") in CURVE_KEPT]
        return model, float(self.status.get("train_seconds") or 0.0)

    def train(self) -> tuple[Any, float]:
        """Build or resume the model, train it to ``train.steps``, save ``model.zip``."""
        from stable_baselines3.common.logger import configure

        spec, cfg = self.spec, self.cfg
        opts = env_options(cfg.env.stack_size, cfg.env.config)
        self.vec_env = make_vec_env(self.scenario, cfg.train.n_envs, seed=train_env_seed(spec.seed),
                                    vec_env=cfg.train.vec_env, **opts)
        model, resumed_from, before = self.build_or_load(self.vec_env)
        if self.note is not None and self.note.startswith("retrain"):
            self.note += (f" from checkpoint step {resumed_from:,}" if resumed_from
                          else " from scratch (no readable checkpoint)")
        self.prepare_logs(resumed_from)
        if resumed_from is None:  # the step-0 network: the untrained baseline of this seed
            self.write_status(signal=self.measure_signal(model))
            self.evaluate_untrained(model, self.eval_env)
        self.clock = clock = Clock(before)
        self.write_status(phase="training", resumed_from=resumed_from,
                          timesteps=int(model.num_timesteps), speed=self.speed_record(model))
        self.logger = configure(str(self.out), ["csv", "tensorboard"])
        model.set_logger(self.logger)
        callbacks = self.callbacks()
        remaining = cfg.train.steps - int(model.num_timesteps)
        if remaining > 0:
            try:
                model.learn(total_timesteps=remaining, callback=callbacks,
                            reset_num_timesteps=resumed_from is None)
            finally:
                self.cast_cache.release()  # never into a later update, whatever stopped learn
        train_seconds = clock.train_seconds()
        self.logger.close()
        self.logger = None
        self.merge_logs()
        atomic_save_model(model, self.out / MODEL_FILE)
        self.write_status(trained=True, timesteps=int(model.num_timesteps),
                          train_seconds=round(train_seconds, 3),
                          periodic_eval_seconds=round(clock.eval_seconds, 3))
        return model, train_seconds

    def measure_signal(self, model: Any) -> dict[str, Any]:
        """The signal check's numbers on this trial's own step-0 network (on a copy of it)."""
        from drivefx_core.signalcheck import measure_signal, scenario_frames

        frames = scenario_frames(self.scenario, env_options(self.cfg.env.stack_size, self.cfg.env.config),
                                 seed=self.spec.seed)
        try:
            return measure_signal(self.spec.extractor, frames, policy=model.policy,
                                  scenario=self.scenario).to_dict()
        except Exception as exc:  # noqa: BLE001 - a network that cannot be measured fails in training
            return {"error": error_line(exc), "passed": None}

    def speed_record(self, model: Any) -> dict[str, Any]:
        """What the speed options resolved to: they change numerics, so every attempt records them."""
        fused = bool(model.policy.optimizer.defaults.get("fused"))  # what SB3 built
        extractor = model.policy.features_extractor
        speed = dict(extractor.resolve_speed(fused_adam=fused))
        if implementation := extractor.runtime_info():
            speed["implementation"] = implementation
        speed["optimizer"] = {"requested": self.spec.extractor_kwargs.get("fused_adam", False),
                              "fused_adam": fused}
        if self.spec.speed_decision:  # "auto", decided once for the arm when it was planned
            speed["planned"] = dict(self.spec.speed_decision)
        return speed

    def callbacks(self) -> CallbackList:
        """bf16 casts once per rollout, checkpoints, periodic evaluation and the progress bar of ``learn``."""
        cfg = self.cfg
        self.progress = self.progress_bar()
        self.checkpointer = AtomicCheckpoint(self, cfg.train.checkpoint_freq,
                                             cfg.train.keep_checkpoints, self.clock)
        self.cast_cache = RolloutCastCache()
        return CallbackList([
            self.cast_cache,  # first: held before the others' rollout-start work, released after
            # before the checkpoint: its rows reach the update saved
            LearningDiagnostics(self.out / DIAGNOSTICS_FILE, self.out / DIAGNOSTICS_LAYERS_FILE),
            self.checkpointer,
            PeriodicEval(self, self.eval_env, cfg.eval.freq,
                         eval_seeds(cfg.eval.periodic_episodes, cfg.eval.first_seed),
                         cfg.eval.deterministic, self.clock),
            self.progress,
        ])

    def progress_bar(self) -> RichProgressCallback:
        """The trial's progress line (every phase, one ETA: drivefx_core.progress), made once."""
        if self.progress is None:
            spec, cfg = self.spec, self.cfg
            self.progress = RichProgressCallback(
                cfg.train.steps, spec.description or f"{spec.label or spec.extractor} seed {spec.seed}",
                enabled=spec.progress and cfg.train.progress and progress_enabled(),
                final_episodes=cfg.eval.episodes, eval_freq=cfg.eval.freq,
                periodic_episodes=cfg.eval.periodic_episodes,
                rollout_size=cfg.ppo.n_steps * cfg.train.n_envs,
            )
        return self.progress

    def evaluate_final(self, model: Any, train_seconds: float, t_start: float) -> TrialResult:
        """The final evaluation on the fixed evaluation seeds: evaluation.json, status ``done``."""
        spec, cfg = self.spec, self.cfg
        self.write_status(phase="evaluating")
        t0 = time.perf_counter()
        with self.progress_bar().evaluating("final", cfg.eval.episodes) as on_episode:
            ev = evaluate(model, self.scenario, seeds=eval_seeds(cfg.eval.episodes, cfg.eval.first_seed),
                          env=self.eval_env, deterministic=cfg.eval.deterministic, on_episode=on_episode)
        eval_seconds = time.perf_counter() - t0
        self.add_curve_row(int(model.num_timesteps), ev, "final", train_seconds)
        model_sha = sha256_file(self.out / MODEL_FILE)
        # the fingerprint and the model's checksum here too: status.json can be rebuilt
        # from this record if it is lost (drivefx_core.integrity)
        record = {**ev.to_dict(), "label": spec.label or spec.extractor, "extractor": spec.extractor,
                  "seed": spec.seed, "train_seconds": round(train_seconds, 3),
                  "eval_seconds": round(eval_seconds, 3), "fingerprint": spec.fingerprint,
                  "model_sha256": model_sha}
        atomic_write_json(self.out / EVALUATION_FILE, record)
        self.write_status(state="done", phase="done", finished=now_iso(),
                          eval_seconds=round(eval_seconds, 3), note=self.note,
                          checksums=TrialFolder(self.out).checksums(),
                          wall_seconds_last_attempt=round(time.perf_counter() - t_start, 3))
        return TrialResult(
            label=spec.label or spec.extractor, extractor=spec.extractor, seed=spec.seed,
            out=str(self.out), state="done", resumed_from=self.status.get("resumed_from"),
            timesteps=int(model.num_timesteps), train_seconds=round(train_seconds, 3),
            evaluation=ev.aggregates(), note=self.note,
        )

    def record_failure(self, exc: BaseException) -> TrialResult:
        """An error: status ``failed`` and error.txt, returned; a stop: ``interrupted``, raised."""
        spec = self.spec
        if isinstance(exc, Exception) and received_signal() is None:
            msg = error_line(exc)
            full = disk_full_cause(exc)
            if full is not None:
                msg = disk_full_message(full, f"trial {self.out}")
            # a full disk may refuse these too: the atomic writes leave the old files
            # whole, and the failed temporary files are gone, so usually they fit
            with contextlib.suppress(OSError):
                atomic_write_text(self.out / ERROR_FILE, traceback.format_exc())
            try:
                self.write_status(state="failed", error=msg, finished=now_iso())
            except OSError:
                if full is None:
                    raise
            if full is not None:  # every other trial would fail the same way: stop here
                raise DiskFullError(full.errno, msg) from None
            return TrialResult(
                label=spec.label or spec.extractor, extractor=spec.extractor, seed=spec.seed,
                out=str(self.out), state="failed", resumed_from=self.status.get("resumed_from"),
                timesteps=self.status.get("timesteps"), error=msg,
            )
        # Ctrl-C, SIGTERM/SIGHUP (drivefx_core.interrupt), ray.cancel, a Ray worker's
        # SystemExit, or an error caused by the stop (a SubprocVecEnv worker killed by
        # the same signal): never leave the trial "running"
        self.record_interruption(exc)
        if isinstance(exc, Exception):
            raise Interrupted(received_signal()) from exc
        raise exc

    def close(self) -> None:
        """Stop the progress bar, close the logger and the envs (also after an error)."""
        if self.progress is not None:
            self.progress.stop()  # the trial's line stays on screen as it ended
        if self.logger is not None:
            with contextlib.suppress(Exception):
                self.logger.close()
        for env in (self.vec_env, self.eval_env):
            if env is not None:
                with contextlib.suppress(Exception):
                    env.close()


def run_trial(spec: TrialSpec | Mapping[str, Any]) -> TrialResult:
    """Train, evaluate and record one trial in ``spec.out``; skip it if already done.

    Self-contained: takes plain data (a :class:`TrialSpec` or its ``to_dict()``),
    imports what it needs, and writes the whole trial folder (see the module doc).
    A failure inside the trial is recorded (``status.json`` ``failed``, ``error.txt``)
    and returned as ``state="failed"``; a settings clash raises ``ConfigError``.
    Ctrl-C, SIGTERM and SIGHUP mark it ``interrupted`` (with a checkpoint at the last
    finished update) and propagate as ``KeyboardInterrupt``.
    """
    if not isinstance(spec, TrialSpec):
        spec = TrialSpec.from_dict(spec)
    check_trial_folder(spec)
    out = Path(spec.out)
    check = check_trial(out)
    config_note = _repair_config(spec) if check.was_done else None
    if check.done:
        res = read_result(out, spec.label, spec.extractor, spec.seed)
        notes = [n for n in (config_note, _repair_curve(out, check.evaluation)) if n]
        res.skipped, res.note = True, "; ".join(notes) or None
        return res
    run = _TrialRun(spec)
    if check.damaged:
        # a finished trial with a damaged file: repair it from what is intact, and say so
        what = check.describe()
        if check.plan == "rebuild-status":
            move_aside(out, STATUS_FILE)
            TrialFolder(out).write_status(rebuilt_status(check, spec.fingerprint,
                                                         Config.from_dict(spec.config).train.steps))
            res = read_result(out, spec.label, spec.extractor, spec.seed)
            res.skipped = True
            res.note = f"repaired: {what}; rebuilt it from evaluation.json (nothing retrained)"
            return res
        if check.plan == "re-evaluate":
            move_aside(out, EVALUATION_FILE)
            run = _TrialRun(spec, reevaluate=True, note=f"re-evaluated from model.zip ({what})")
        else:
            for name in (MODEL_FILE, EVALUATION_FILE):
                move_aside(out, name)
            run = _TrialRun(spec, note=f"retrained ({what})")
    with stop_on_signals():  # SIGTERM/SIGHUP stop it like Ctrl-C (drivefx_core.interrupt)
        return run.run()


def _repair_curve(out: Path, record: Mapping[str, Any] | None) -> str | None:
    """A finished trial's ``eval_curve.csv`` without its final row: rewrite that row from
    ``evaluation.json`` and keep the readable periodic rows (the damaged file is kept)."""
    fields, rows = read_csv(out / EVAL_CURVE_FILE)
    if record is None or (fields == _TrialRun.CURVE_FIELDS and any(r.get("kind") == "final" for r in rows)):
        return None
    kept = [r for r in rows if fields == _TrialRun.CURVE_FIELDS and r.get("kind") == "periodic"]
    why = "missing" if not (out / EVAL_CURVE_FILE).exists() else "damaged"
    move_aside(out, EVAL_CURVE_FILE)
    ev = Evaluation.from_dict(record)
    final = {"timesteps": int(record.get("timesteps") or 0), "kind": "final", **ev.aggregates(),
             "train_seconds": record.get("train_seconds", "")}
    _write_csv(out / EVAL_CURVE_FILE, _TrialRun.CURVE_FIELDS, [*kept, final])
    return (f"repaired: {EVAL_CURVE_FILE} was {why}; rewrote its final row from evaluation.json "
            f"({len(kept)} periodic row(s) kept)")


def _repair_config(spec: TrialSpec) -> str | None:
    """Write ``config.json`` again when it is damaged (check_trial_folder vouched for the spec)."""
    out = Path(spec.out)
    why = TrialFolder(out).config_problem(spec.fingerprint)
    if why is None:
        return None
    move_aside(out, CONFIG_FILE)
    _TrialRun(spec).write_static_files(command=False)
    return f"repaired: {CONFIG_FILE} was {why}; rewrote it from the requested settings (nothing retrained)"


def make_trial_spec(
    extractor: str,
    seed: int,
    out: str | os.PathLike,
    config: Config,
    *,
    pretrained: bool | None = None,
    notices: Sequence[str] = (),
    command: Sequence[str] = (),
    progress: bool = False,
    description: str = "",
    extractor_kwargs: Mapping[str, Any] | None = None,
    speed_decision: Mapping[str, Any] | None = None,
) -> TrialSpec:
    """A :class:`TrialSpec` for ``extractor``/``seed`` from a resolved config.

    ``extractor_kwargs`` (default: the config's for this extractor) are the arm's
    with its ``"auto"`` speed options already made concrete at planning, and
    ``speed_decision`` says how (see :class:`TrialSpec`).
    """
    if extractor_kwargs is None:
        extractor_kwargs = config.extractor_kwargs(extractor, pretrained=pretrained)
    kwargs = dict(extractor_kwargs)
    pre = bool(kwargs.get("pretrained") or kwargs.get("weights"))
    return TrialSpec(
        extractor=extractor,
        extractor_kwargs=kwargs,
        seed=int(seed),
        out=str(out),
        config=config.to_dict(),
        label=arm_label(extractor, pre),
        notices=tuple(notices),
        command=tuple(str(c) for c in command),
        progress=progress,
        description=description,
        speed_decision=dict(speed_decision) if speed_decision else None,
    )


__all__ = [
    "finished_result",
    "DrivefxError",
    "TrialResult",
    "TrialSpec",
    "arm_folder",
    "arm_label",
    "check_trial_folder",
    "checkpoints",
    "is_done",
    "make_trial_spec",
    "read_result",
    "run_trial",
    "train_env_seed",
]
