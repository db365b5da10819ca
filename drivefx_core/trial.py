"""One trial: train PPO with one extractor and one seed, evaluate it, write its folder.

:func:`run_trial` is self-contained (a :class:`TrialSpec` of plain data in, a
:class:`TrialResult` of plain data out), so an executor may run it in another
process or on another machine and get the same folder::

    <trial>/config.json      resolved config, extractor kwargs, seeds, fingerprint, notices
    <trial>/versions.json    python, torch, SB3, highway-env, gymnasium, drivefx, plugins
    <trial>/command.txt      the command line of every attempt, one per line
    <trial>/status.json      state running|done|failed, error, timings, attempts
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

from drivefx_core.config import TRAIN_SEED_STRIDE, Config, fingerprint_settings
from drivefx_core.errors import ConfigError, DrivefxError
from drivefx_core.evaluation import Evaluation, env_options, eval_seeds, evaluate
from drivefx_core.provenance import (
    atomic_save_model,
    atomic_write_json,
    atomic_write_text,
    fingerprint,
    format_command,
    now_iso,
    read_json,
    versions,
)

FORMAT_VERSION = 1
CONFIG_FILE = "config.json"
STATUS_FILE = "status.json"
EVALUATION_FILE = "evaluation.json"
MODEL_FILE = "model.zip"
VERSIONS_FILE = "versions.json"
COMMAND_FILE = "command.txt"
EVAL_CURVE_FILE = "eval_curve.csv"
PROGRESS_FILE = "progress.csv"
PROGRESS_BEFORE_FILE = "progress.resumed.csv"
ERROR_FILE = "error.txt"
CHECKPOINT_DIR = "checkpoints"
UNTRAINED_FILE = "evaluation_untrained.json"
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

    @property
    def pretrained(self) -> bool:
        return bool(self.extractor_kwargs.get("pretrained") or self.extractor_kwargs.get("weights"))

    def settings(self) -> dict[str, Any]:
        """What the fingerprint covers: extractor, its kwargs, seed, result-relevant config."""
        return {
            "extractor": self.extractor,
            "extractor_kwargs": dict(self.extractor_kwargs),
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
    state: str  # done | failed | running (a folder whose trial never finished)
    skipped: bool = False  # was already done: nothing trained
    resumed_from: int | None = None
    timesteps: int | None = None
    train_seconds: float | None = None
    evaluation: dict[str, Any] | None = field(default=None)  # Evaluation aggregates
    error: str | None = None

    @property
    def done(self) -> bool:
        return self.state == "done"


# -- folder helpers ----------------------------------------------------------


def is_done(folder: str | os.PathLike) -> bool:
    """A finished trial: ``status.json`` says done and ``evaluation.json`` exists."""
    folder = Path(folder)
    status = read_json(folder / STATUS_FILE) or {}
    return status.get("state") == "done" and (folder / EVALUATION_FILE).is_file()


def read_result(folder: str | os.PathLike, label: str = "", extractor: str = "", seed: int = -1) -> TrialResult:
    """The result recorded in a trial folder (``state`` ``missing`` if it has none)."""
    folder = Path(folder)
    status = read_json(folder / STATUS_FILE) or {}
    cfg = read_json(folder / CONFIG_FILE) or {}
    ev = read_json(folder / EVALUATION_FILE) if is_done(folder) else None
    agg = None
    if ev is not None:
        agg = Evaluation.from_dict(ev).aggregates()
    return TrialResult(
        label=cfg.get("label", label),
        extractor=cfg.get("extractor", extractor),
        seed=cfg.get("seed", seed),
        out=str(folder),
        state=status.get("state", "missing") if status else "missing",
        resumed_from=status.get("resumed_from"),
        timesteps=status.get("timesteps"),
        train_seconds=status.get("train_seconds"),
        evaluation=agg,
        error=status.get("error"),
    )


def check_trial_folder(spec: TrialSpec) -> None:
    """Refuse a folder that holds a different trial (other settings or not a trial)."""
    out = Path(spec.out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"trial folder {str(out)!r} is a file; pass a folder path with --out.")
    if (out / "study.json").exists():
        raise ConfigError(
            f"{str(out)!r} is a study folder (it has study.json); give the trial its own --out folder."
        )
    old = read_json(out / CONFIG_FILE)
    if old is None:
        if out.is_dir() and any(not p.name.startswith(".") for p in out.iterdir()):
            raise ConfigError(
                f"{str(out)!r} is not empty and holds no drivefx trial (no readable config.json); "
                "use a new or empty --out folder."
            )
        return
    if old.get("fingerprint") != spec.fingerprint:
        from drivefx_core.provenance import diff_keys

        diffs = diff_keys(old.get("settings", {}), spec.settings())
        what = "; ".join(diffs[:3]) + (f"; +{len(diffs) - 3} more" if len(diffs) > 3 else "")
        raise ConfigError(
            f"{str(out)!r} already holds a trial with other settings ({what or 'fingerprint differs'}); "
            "rerun with the same settings to resume it, or use another --out folder."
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


def _read_csv(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    try:
        text = path.read_text(encoding="utf-8")
    except OSError:
        return [], []
    reader = csv.DictReader(io.StringIO(text))
    rows = [r for r in reader if None not in r and all(v is not None for v in r.values())]
    return list(reader.fieldnames or []), rows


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


def _callbacks():
    """Callback classes (defined lazily so importing this module stays light)."""
    from stable_baselines3.common.callbacks import BaseCallback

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

        def _on_rollout_start(self) -> None:
            if self.freq and self.num_timesteps - self.last >= self.freq:
                self.last = self.num_timesteps
                self.trial.save_checkpoint(self.model, self.clock.train_seconds(), self.keep)

        def _on_step(self) -> bool:
            return True

    class PeriodicEval(BaseCallback):
        """Evaluate on the fixed eval seeds every ``freq`` env steps; rows go to eval_curve.csv."""

        def __init__(self, trial: _TrialRun, env: Any, freq: int, seeds: list[int], deterministic: bool, clock: Clock) -> None:
            super().__init__()
            self.trial, self.env, self.freq, self.seeds = trial, env, freq, seeds
            self.deterministic, self.clock = deterministic, clock

        def _on_training_start(self) -> None:
            self.last = self.num_timesteps

        def _on_rollout_start(self) -> None:
            if self.freq and self.num_timesteps - self.last >= self.freq:
                self.last = self.num_timesteps
                t0 = time.perf_counter()
                ev = evaluate(self.model, self.trial.scenario, seeds=self.seeds, env=self.env,
                              deterministic=self.deterministic)
                self.trial.add_curve_row(self.num_timesteps, ev, "periodic")
                self.logger.record("eval/mean_return", ev.mean_return)
                self.logger.record("eval/mean_survival_s", ev.mean_survival_s)
                self.logger.record("eval/crash_rate", ev.crash_rate)
                self.clock.eval_seconds += time.perf_counter() - t0

        def _on_step(self) -> bool:
            return True

    return Clock, AtomicCheckpoint, PeriodicEval


# -- the run -----------------------------------------------------------------


class _TrialRun:
    CURVE_FIELDS = [
        "timesteps", "kind", "episodes", "mean_return", "std_return", "mean_survival_s",
        "mean_steps", "crash_rate", "off_road_rate", "time_limit_rate", "train_seconds",
    ]

    def __init__(self, spec: TrialSpec) -> None:
        self.spec = spec
        self.out = Path(spec.out)
        self.cfg = Config.from_dict(spec.config)
        self.scenario = self.cfg.env.scenario
        self.status: dict[str, Any] = read_json(self.out / STATUS_FILE) or {}
        self.curve: list[dict[str, Any]] = []
        self.clock = None

    # -- files
    def write_status(self, **changes: Any) -> None:
        self.status.update(changes, updated=now_iso())
        atomic_write_json(self.out / STATUS_FILE, self.status)

    def add_curve_row(self, timesteps: int, ev: Evaluation, kind: str, train_seconds: float | None = None) -> None:
        row = {"timesteps": int(timesteps), "kind": kind, **ev.aggregates()}
        if train_seconds is None and self.clock is not None:
            train_seconds = self.clock.train_seconds()
        row["train_seconds"] = "" if train_seconds is None else round(train_seconds, 3)
        self.curve.append(row)
        _write_csv(self.out / EVAL_CURVE_FILE, self.CURVE_FIELDS, self.curve)

    def save_checkpoint(self, model: Any, train_seconds: float, keep: int) -> None:
        d = self.out / CHECKPOINT_DIR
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

    def write_static_files(self) -> None:
        from drivefx_core.extractor import DrivefxExtractor

        spec, cfg = self.spec, self.cfg
        seeds = {
            "trial": spec.seed,
            "ppo": spec.seed,
            "train_envs": [train_env_seed(spec.seed) + i for i in range(cfg.train.n_envs)],
            "eval": eval_seeds(cfg.eval.episodes, cfg.eval.first_seed),
            "periodic_eval": eval_seeds(cfg.eval.periodic_episodes, cfg.eval.first_seed),
        }
        atomic_write_json(
            self.out / CONFIG_FILE,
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
                "fingerprint": spec.fingerprint,
                "settings": spec.settings(),
                "config": cfg.to_dict(),
            },
        )
        atomic_write_json(self.out / VERSIONS_FILE, versions())
        line = format_command(spec.command) if spec.command else "(python API)"
        prev = ""
        with contextlib.suppress(OSError):
            prev = (self.out / COMMAND_FILE).read_text(encoding="utf-8")
        atomic_write_text(self.out / COMMAND_FILE, prev + f"{now_iso()}  {line}\n")

    def evaluate_untrained(self, model: Any, eval_env: Any) -> None:
        """Evaluate the network before learning: evaluation_untrained.json and the curve's step 0."""
        from drivefx_core.baselines import evaluate_untrained

        t0 = time.perf_counter()
        self.write_status(phase="evaluating untrained")
        record = evaluate_untrained(model, self.out, self.spec.config, eval_env)
        self.add_curve_row(0, Evaluation.from_dict(record), "untrained", 0.0)
        self.write_status(untrained_eval_seconds=round(time.perf_counter() - t0, 3))

    # -- logs on resume
    def prepare_logs(self, resumed_from: int | None) -> None:
        progress, before = self.out / PROGRESS_FILE, self.out / PROGRESS_BEFORE_FILE
        curve_fields, curve = _read_csv(self.out / EVAL_CURVE_FILE)
        if resumed_from is None:
            for p in [progress, before, self.out / EVAL_CURVE_FILE, *self.out.glob("events.out.tfevents.*")]:
                with contextlib.suppress(OSError):
                    p.unlink()
            self.curve = []
            return
        # keep what was logged up to the checkpoint; the steps after it are trained again
        f1, r1 = _read_csv(before)
        f2, r2 = _read_csv(progress)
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
        f1, r1 = _read_csv(before)
        f2, r2 = _read_csv(progress)
        _write_csv(progress, _union(f1, f2), r1 + r2)
        before.unlink()

    # -- model
    def build_or_load(self, vec_env: Any) -> tuple[Any, int | None, float]:
        """A new PPO, or the newest readable checkpoint; (model, resumed_from, train_seconds)."""
        from stable_baselines3 import PPO
        from stable_baselines3.common.utils import set_random_seed

        from drivefx_core.extractor import loading_saved_model, policy_kwargs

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
        model = PPO("CnnPolicy", vec_env, policy_kwargs=pk, seed=spec.seed, verbose=0, **cfg.ppo_kwargs())
        vec_env.seed(env_seed)  # PPO(seed=...) re-seeded the envs with seed + i
        return model, None, 0.0

    def run(self) -> TrialResult:
        from stable_baselines3 import PPO
        from stable_baselines3.common.callbacks import CallbackList
        from stable_baselines3.common.logger import configure

        from drivefx_core.extractor import loading_saved_model
        from drivefx_core.progress import RichProgressCallback, progress_enabled
        from drivefx_core.scenarios import make_env, make_vec_env

        spec, cfg = self.spec, self.cfg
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
            "trained": bool(prev.get("trained")) and (self.out / MODEL_FILE).is_file(),
            "train_seconds": prev.get("train_seconds"),
            "eval_seconds": None,
            "error": None,
        }
        self.write_status()
        if cfg.train.torch_threads:
            import torch

            torch.set_num_threads(cfg.train.torch_threads)
        opts = env_options(cfg.env.stack_size, cfg.env.config)
        vec_env = eval_env = model = progress = logger = None
        t_start = time.perf_counter()
        try:
            eval_env = make_env(self.scenario, **opts)
            if self.status["trained"]:
                # killed while evaluating: the final model is there
                with loading_saved_model():
                    model = PPO.load(self.out / MODEL_FILE, device=cfg.ppo.device)
                self.curve = _read_csv(self.out / EVAL_CURVE_FILE)[1]
                self.curve = [r for r in self.curve if r.get("kind") in CURVE_KEPT]
                train_seconds = float(self.status.get("train_seconds") or 0.0)
            else:
                vec_env = make_vec_env(self.scenario, cfg.train.n_envs, seed=train_env_seed(spec.seed), **opts)
                model, resumed_from, before = self.build_or_load(vec_env)
                self.prepare_logs(resumed_from)
                if resumed_from is None:  # the step-0 network: the untrained baseline of this seed
                    self.evaluate_untrained(model, eval_env)
                Clock, AtomicCheckpoint, PeriodicEval = _callbacks()
                self.clock = clock = Clock(before)
                # what the speed options resolved to ("auto" is measured here, once):
                # they change numerics, so every attempt records them
                fused = bool(model.policy.optimizer.defaults.get("fused"))  # what SB3 built
                extractor = model.policy.features_extractor
                speed = dict(extractor.resolve_speed(fused_adam=fused))
                if implementation := extractor.runtime_info():
                    speed["implementation"] = implementation
                speed["optimizer"] = {"requested": spec.extractor_kwargs.get("fused_adam", False),
                                      "fused_adam": fused}
                self.write_status(phase="training", resumed_from=resumed_from,
                                  timesteps=int(model.num_timesteps), speed=speed)
                logger = configure(str(self.out), ["csv", "tensorboard"])
                model.set_logger(logger)
                progress = RichProgressCallback(
                    cfg.train.steps, spec.description or f"{spec.label or spec.extractor} seed {spec.seed}",
                    enabled=spec.progress and cfg.train.progress and progress_enabled(),
                )
                callbacks = CallbackList([
                    AtomicCheckpoint(self, cfg.train.checkpoint_freq, cfg.train.keep_checkpoints, clock),
                    PeriodicEval(self, eval_env, cfg.eval.freq,
                                 eval_seeds(cfg.eval.periodic_episodes, cfg.eval.first_seed),
                                 cfg.eval.deterministic, clock),
                    progress,
                ])
                remaining = cfg.train.steps - int(model.num_timesteps)
                if remaining > 0:
                    model.learn(total_timesteps=remaining, callback=callbacks,
                                reset_num_timesteps=resumed_from is None)
                train_seconds = clock.train_seconds()
                logger.close()
                logger = None
                self.merge_logs()
                atomic_save_model(model, self.out / MODEL_FILE)
                self.write_status(trained=True, timesteps=int(model.num_timesteps),
                                  train_seconds=round(train_seconds, 3),
                                  periodic_eval_seconds=round(clock.eval_seconds, 3))
            # final evaluation on the fixed evaluation seeds
            self.write_status(phase="evaluating")
            t0 = time.perf_counter()
            ev = evaluate(model, self.scenario, seeds=eval_seeds(cfg.eval.episodes, cfg.eval.first_seed),
                          env=eval_env, deterministic=cfg.eval.deterministic)
            eval_seconds = time.perf_counter() - t0
            self.add_curve_row(int(model.num_timesteps), ev, "final", train_seconds)
            record = {**ev.to_dict(), "label": spec.label or spec.extractor, "extractor": spec.extractor,
                      "seed": spec.seed, "train_seconds": round(train_seconds, 3),
                      "eval_seconds": round(eval_seconds, 3)}
            atomic_write_json(self.out / EVALUATION_FILE, record)
            self.write_status(state="done", phase="done", finished=now_iso(),
                              eval_seconds=round(eval_seconds, 3),
                              wall_seconds_last_attempt=round(time.perf_counter() - t_start, 3))
            return TrialResult(
                label=spec.label or spec.extractor, extractor=spec.extractor, seed=spec.seed,
                out=str(self.out), state="done", resumed_from=self.status.get("resumed_from"),
                timesteps=int(model.num_timesteps), train_seconds=round(train_seconds, 3),
                evaluation=ev.aggregates(),
            )
        except KeyboardInterrupt:
            self.write_status(state="failed", error="interrupted (KeyboardInterrupt); rerun to resume")
            raise
        except Exception as exc:
            msg = f"{type(exc).__name__}: {exc}".splitlines()[0] if str(exc) else type(exc).__name__
            atomic_write_text(self.out / ERROR_FILE, traceback.format_exc())
            self.write_status(state="failed", error=msg, finished=now_iso())
            return TrialResult(
                label=spec.label or spec.extractor, extractor=spec.extractor, seed=spec.seed,
                out=str(self.out), state="failed", resumed_from=self.status.get("resumed_from"),
                timesteps=self.status.get("timesteps"), error=msg,
            )
        finally:
            if progress is not None:
                progress._on_training_end()
            if logger is not None:
                with contextlib.suppress(Exception):
                    logger.close()
            for env in (vec_env, eval_env):
                if env is not None:
                    with contextlib.suppress(Exception):
                        env.close()


def run_trial(spec: TrialSpec | Mapping[str, Any]) -> TrialResult:
    """Train, evaluate and record one trial in ``spec.out``; skip it if already done.

    Self-contained: takes plain data (a :class:`TrialSpec` or its ``to_dict()``),
    imports what it needs, and writes the whole trial folder (see the module doc).
    A failure inside the trial is recorded (``status.json`` ``failed``, ``error.txt``)
    and returned as ``state="failed"``; a settings clash raises ``ConfigError``.
    """
    if not isinstance(spec, TrialSpec):
        spec = TrialSpec.from_dict(spec)
    check_trial_folder(spec)
    if is_done(spec.out):
        res = read_result(spec.out, spec.label, spec.extractor, spec.seed)
        res.skipped = True
        return res
    return _TrialRun(spec).run()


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
) -> TrialSpec:
    """A :class:`TrialSpec` for ``extractor``/``seed`` from a resolved config."""
    kwargs = config.extractor_kwargs(extractor, pretrained=pretrained)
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
    )


__all__ = [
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
