"""Evaluation conditions: a trained trial evaluated on another scenario and/or perturbed.

A :class:`Condition` is a target scenario (``None``: the trial's own) and a list
of perturbations with levels. :func:`evaluate_trial` plays the trial's fixed
evaluation seeds under it with the trial's deterministic flag; everything that
can be refused (unknown names, another action space, a perturbation the scenario
does not define, an observation space the model cannot take) is refused by
:func:`check_condition` before any episode runs.

What carries over to another scenario: the frame stack and the trial's
``observation`` settings (shape, weights, scaling) and fast-path flags, so the
observation space is the model's. The target's own duration, traffic and reward
apply: its return is the target scenario's reward (compare survival across
scenarios, docs/robustness.md).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import drivefx_core.robustness.perturbations as P
from drivefx_core.config import Config
from drivefx_core.errors import ConfigError
from drivefx_core.evaluation import env_options, eval_seeds, evaluate
from drivefx_core.extractor import loading_saved_model
from drivefx_core.numbers import check_positive_int
from drivefx_core.provenance import atomic_write_json, fingerprint
from drivefx_core.scenarios import get_scenario, list_scenarios, make_env
from drivefx_core.study import check_out_dir
from drivefx_core.trialfolder import TrialFolder

IN_DISTRIBUTION = "in_distribution"
#: env config keys that carry over to another scenario (the rest is scenario-specific):
#: what the agent sees and how the simulation is computed (``backend``: a trial trained
#: on stock highway-env is evaluated on stock highway-env elsewhere too)
CARRIED_KEYS = ("observation", "fast_render", "fast_lanes", "backend")


@dataclass(frozen=True)
class Condition:
    """A target scenario (``None``: the trial's) and perturbations ``((name, level), ...)``."""

    scenario: str | None = None
    perturbations: tuple[tuple[str, int], ...] = field(default_factory=tuple)

    @property
    def id(self) -> str:
        """``in_distribution``, ``scenario=highway``, ``noise=2``, ``scenario=merge+delay=1``."""
        parts = ([f"scenario={self.scenario}"] if self.scenario else []) + [
            f"{n}={lv}" for n, lv in self.perturbations
        ]
        return "+".join(parts) or IN_DISTRIBUTION

    @property
    def file_name(self) -> str:
        return self.id.replace("=", "_").replace("+", "__") + ".json"

    @property
    def perturbation(self) -> str | None:
        """The one perturbation's name (None for none or several)."""
        return self.perturbations[0][0] if len(self.perturbations) == 1 else None

    @property
    def level(self) -> int | None:
        return self.perturbations[0][1] if len(self.perturbations) == 1 else None

    def parameters(self, trial_scenario: str) -> dict[str, Any]:
        """Exactly what the condition changes (stored in every cell: a changed table recomputes)."""
        return {
            "scenario": self.scenario or trial_scenario,
            "perturbations": [
                {"name": n, "level": lv, "kind": P.get_perturbation(n).kind,
                 "parameter": P.get_perturbation(n).parameter, "value": P.get_perturbation(n).value(lv)}
                for n, lv in self.perturbations
            ],
        }


def parse_condition(scenario: str | None = None, perturb: Sequence[str] = ()) -> Condition:
    """A condition from ``--scenario NAME`` and ``--perturb KIND=LEVEL`` strings."""
    name = get_scenario(scenario).name if scenario else None
    items = [P.parse_perturb(t) for t in perturb]
    seen = [n for n, _ in items]
    dup = sorted({n for n in seen if seen.count(n) > 1})
    if dup:
        raise ConfigError(f"--perturb {dup[0]} is given twice; pass each perturbation once.")
    return Condition(name, tuple(items))


@dataclass
class TrialRun:
    """A finished trial folder: its config, fingerprint and model path."""

    folder: Path
    meta: dict[str, Any]
    config: Config

    @property
    def scenario(self) -> str:
        return self.config.env.scenario

    @property
    def fingerprint(self) -> str:
        return str(self.meta.get("fingerprint", ""))

    @property
    def model_path(self) -> Path:
        return TrialFolder(self.folder).model_path

    def eval_seeds(self, episodes: int | None = None) -> list[int]:
        return eval_seeds(episodes or self.config.eval.episodes, self.config.eval.first_seed)


def load_trial(run: str | os.PathLike) -> TrialRun:
    """The trial folder ``run`` (with config.json and model.zip); one-line ``ConfigError`` otherwise."""
    folder = Path(run).expanduser()
    if not folder.is_dir():
        raise ConfigError(f"run {str(folder)!r} is not a folder; pass a trial folder (it holds model.zip).")
    if (folder / "study.json").exists():
        raise ConfigError(
            f"{str(folder)!r} is a study folder; pass one of its trial folders, e.g. "
            f"{str(folder)}/<extractor>/seed_0 (or use drivefx robustness {str(folder)})."
        )
    tf = TrialFolder(folder)
    if tf.read_config() is None:
        raise ConfigError(f"{str(folder)!r} has no readable config.json; it is not a drivefx trial folder.")
    if not tf.model_path.is_file() and not tf.check(model=False).was_done:
        raise ConfigError(
            f"{str(folder)!r} has no model.zip (training did not finish); rerun its train/compare "
            "command to resume it."
        )
    meta = tf.open_finished(model=True).meta  # the checks compare runs, model checksum included
    return TrialRun(folder, meta, Config.from_dict(meta["config"]))


def compatible_scenarios(scenario: str) -> list[str]:
    """The other scenarios with the same action space as ``scenario`` (paper: highway, merge)."""
    own = get_scenario(scenario)
    return [s.name for s in list_scenarios() if s.name != own.name and s.action_space == own.action_space]


def check_action_space(trained_on: str, target: str, who: str = "the trial was",
                       policy: str = "its policy") -> None:
    """Refuse, in one line, a target scenario whose action space the policy was not trained for."""
    own, tgt = get_scenario(trained_on), get_scenario(target)
    if tgt.action_space != own.action_space:
        ok = ", ".join(compatible_scenarios(own.name)) or "none"
        raise ConfigError(
            f"scenario {tgt.name!r} has action space {tgt.action_space}, but {who} trained "
            f"on {own.name!r} with {own.action_space}: {policy} cannot act there; "
            f"use a scenario with the same action space ({ok})."
        )


def check_condition(trial: TrialRun, condition: Condition) -> None:
    """Refuse, in one line and before any episode, what cannot be evaluated (no env is made)."""
    target = get_scenario(condition.scenario or trial.scenario)
    check_action_space(trial.scenario, target.name)
    for name, _ in condition.perturbations:
        P.check_supported(name, target.name)


def env_settings(trial: TrialRun, condition: Condition) -> tuple[str, dict[str, Any]]:
    """``(scenario, make_env options)`` of ``condition`` for ``trial``."""
    target = condition.scenario or trial.scenario
    base = dict(trial.config.env.config or {})
    if target != trial.scenario:
        base = {k: v for k, v in base.items() if k in CARRIED_KEYS}
    cfg = P.env_config(condition.perturbations, target, base)
    return target, env_options(trial.config.env.stack_size, cfg or None)


def make_condition_env(trial: TrialRun, condition: Condition, model: Any = None,
                       cache: dict[str, Any] | None = None):
    """The env of ``condition`` (perturbation wrapper included); checks the model's spaces.

    ``cache``: base envs by their settings, reused across conditions that differ only in
    observation perturbations (every episode resets with its seed, so reuse changes
    nothing; the caller closes them). Without it the env is the caller's to close.
    """
    check_condition(trial, condition)
    target, opts = env_settings(trial, condition)
    key = fingerprint({"scenario": target, **opts})
    if cache is not None and key in cache:
        base = cache[key]
    else:
        base = make_env(target, **opts)
        if cache is not None:
            cache[key] = base
    env = P.wrap(base, condition.perturbations)
    if model is not None:
        _check_spaces(model, env, target, trial)
    return env


def _check_spaces(model: Any, env: Any, target: str, trial: TrialRun) -> None:
    for what, mine, theirs in (("observation", env.observation_space, model.observation_space),
                               ("action", env.action_space, model.action_space)):
        same = (getattr(mine, "shape", None) == getattr(theirs, "shape", None)
                and getattr(mine, "dtype", None) == getattr(theirs, "dtype", None))
        if same and hasattr(mine, "low"):
            import numpy as np

            same = bool(np.array_equal(mine.low, theirs.low) and np.array_equal(mine.high, theirs.high))
        if not same:
            env.close()
            raise ConfigError(
                f"scenario {target!r} gives {what} space {mine}, but the model of {str(trial.folder)!r} "
                f"takes {theirs}; evaluate it where the spaces match (same frame size and stack)."
            )


def load_model(trial: TrialRun):
    """The trial's PPO model on the CPU."""
    from stable_baselines3 import PPO

    with loading_saved_model():
        return PPO.load(trial.model_path, device="cpu")


def evaluate_trial(trial: TrialRun, condition: Condition, seeds: Sequence[int], model: Any = None,
                   env_cache: dict[str, Any] | None = None):
    """Play ``seeds`` under ``condition`` with the trial's model: an ``Evaluation``.

    ``env_cache``: see :func:`make_condition_env` (the caller closes its envs).
    """
    check_condition(trial, condition)
    model = model if model is not None else load_model(trial)
    env = make_condition_env(trial, condition, model, env_cache)
    target = condition.scenario or trial.scenario
    try:
        return evaluate(model, target, seeds=list(seeds), env=env,
                        deterministic=trial.config.eval.deterministic)
    finally:
        if env_cache is None:
            env.close()


def evaluate_run_under(
    run: str | os.PathLike,
    scenario: str | None = None,
    perturb: Sequence[str] = (),
    episodes: int | None = None,
    out: str | os.PathLike | None = None,
):
    """``drivefx evaluate RUN --scenario NAME --perturb KIND=LEVEL``: everything checked first."""
    trial = load_trial(run)
    condition = parse_condition(scenario, perturb)
    check_condition(trial, condition)
    check_positive_int(episodes, "--episodes", none=True)
    if out is not None:
        out = Path(out).expanduser()
        if out.is_dir():
            raise ConfigError(f"--out {str(out)!r} is a folder; pass a .json file path.")
        check_out_dir(out.parent if str(out.parent) else ".", what="folder of --out")
    ev = evaluate_trial(trial, condition, trial.eval_seeds(episodes))
    if out is not None:
        atomic_write_json(out, {**ev.to_dict(), "run": str(trial.folder), "extractor": trial.meta.get("extractor"),
                                "seed": trial.meta.get("seed"), "condition": condition.id,
                                "parameters": condition.parameters(trial.scenario)})
    return ev, condition


__all__ = [
    "IN_DISTRIBUTION",
    "Condition",
    "TrialRun",
    "check_condition",
    "compatible_scenarios",
    "env_settings",
    "evaluate_run_under",
    "evaluate_trial",
    "load_model",
    "load_trial",
    "make_condition_env",
    "parse_condition",
]
