"""One attempt at a trial, in named steps: :class:`_TrialRun`.

:meth:`_TrialRun.run` goes through ``start`` (config.json, versions.json,
command.txt, a ``running`` status.json), ``train`` (or ``reload_trained`` when the
final model is there already), ``evaluate_final`` (evaluation.json, status
``done``), and ``record_failure``/``close`` on the way out. What a call of
:func:`~drivefx_core.trial.run.run_trial` does with the folder it finds (skip,
repair, re-evaluate, retrain) is decided before an attempt starts.
"""

from __future__ import annotations

import contextlib
import os
import time
import traceback
from pathlib import Path
from typing import Any

from stable_baselines3.common.callbacks import CallbackList

from drivefx_core.allocator import apply_allocator
from drivefx_core.baselines import evaluate_untrained
from drivefx_core.castcache import RolloutCastCache
from drivefx_core.config import Config, check_device
from drivefx_core.diagnostics import LearningDiagnostics
from drivefx_core.errors import (
    DiskFullError,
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
from drivefx_core.interrupt import Interrupted
from drivefx_core.interrupt import describe as describe_interrupt
from drivefx_core.interrupt import received as received_signal
from drivefx_core.progress import RichProgressCallback, progress_enabled
from drivefx_core.provenance import (
    atomic_save_model,
    atomic_write_json,
    atomic_write_text,
    format_command,
    now_iso,
    read_csv,
    read_json,
    versions,
)
from drivefx_core.scenarios import make_env, make_vec_env
from drivefx_core.trial.callbacks import AtomicCheckpoint, Clock, PeriodicEval
from drivefx_core.trial.csvlogs import (
    CURVE_FIELDS,
    CURVE_KEPT,
    logs_up_to,
    merge_progress,
    write_csv,
)
from drivefx_core.trial.results import TrialResult, checkpoints
from drivefx_core.trial.spec import TrialSpec, train_env_seed
from drivefx_core.trialfolder import (
    CHECKPOINT_DIR,
    COMMAND_FILE,
    DIAGNOSTICS_FILE,
    DIAGNOSTICS_LAYERS_FILE,
    ERROR_FILE,
    EVAL_CURVE_FILE,
    EVALUATION_FILE,
    MODEL_FILE,
    STATUS_FILE,
    VERSIONS_FILE,
    TrialFolder,
    move_aside,
    sha256_file,
    usable_status,
)

#: the format of config.json and status.json
FORMAT_VERSION = 1


#: status.json entries about the step-0 network, kept by a resumed attempt
STEP0_RECORDS = ("signal", "untrained_eval_seconds")


class _TrialRun:
    """One attempt at the trial of ``spec``: its status, its curve rows, what it opens and closes.

    ``reevaluate``: model.zip is intact and evaluation.json was damaged (evaluate again, do
    not train); ``note``: what this run does besides training, recorded in status.json.
    """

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
        write_csv(self.out / EVAL_CURVE_FILE, CURVE_FIELDS, self.curve)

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
        if cfg.train.torch_threads:  # before versions.json records the count the trial runs with
            import torch

            torch.set_num_threads(cfg.train.torch_threads)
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
        # what was measured on the step-0 network: a resume does not measure it again
        # (train() does, and overwrites these, when it starts from scratch)
        self.status.update({k: prev[k] for k in STEP0_RECORDS if k in prev})
        self.write_status()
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
        self.curve = logs_up_to(self.out, resumed_from)  # a resume trains the steps after it again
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
        merge_progress(self.out)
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
        # from this record if it is lost (drivefx_core.trialfolder.checks)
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
