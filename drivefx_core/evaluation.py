"""Evaluate a trained policy: survival time, return, crash and off-road rates.

An episode ends when the car crashes, leaves the road (``terminated``) or hits
the scenario's time limit (``truncated``). Survival time is the episode length
in seconds: ``steps / policy_frequency``. Evaluation episodes use fixed seeds
(``eval.first_seed + i``, default 1_000_000 + i), never used for training
(training env ``i`` of trial seed ``s`` is seeded ``1000 * s + i``), and
deterministic actions, so every extractor faces the same races.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

from drivefx_core.config import EVAL_SEED_FLOOR
from drivefx_core.errors import ConfigError
from drivefx_core.numbers import not_positive_int
from drivefx_core.scenarios import get_scenario, make_env

TERMINAL_REASONS = ("crash", "off_road", "time_limit", "arrived")


@dataclass
class EpisodeRecord:
    """One evaluation episode."""

    seed: int
    steps: int
    survival_s: float
    episode_return: float
    termination_reason: str  # crash | off_road | time_limit | arrived | other
    crashed: bool
    off_road: bool


@dataclass
class Evaluation:
    """Per-episode records and their aggregates."""

    scenario: str
    policy_frequency: float
    deterministic: bool
    episodes: list[EpisodeRecord] = field(default_factory=list)
    timesteps: int | None = None  # training steps of the evaluated model

    @property
    def n_episodes(self) -> int:
        return len(self.episodes)

    def _mean(self, values: Sequence[float]) -> float:
        return float(statistics.fmean(values)) if values else math.nan

    @property
    def mean_return(self) -> float:
        return self._mean([e.episode_return for e in self.episodes])

    @property
    def std_return(self) -> float:
        r = [e.episode_return for e in self.episodes]
        return float(statistics.pstdev(r)) if r else math.nan

    @property
    def mean_survival_s(self) -> float:
        return self._mean([e.survival_s for e in self.episodes])

    @property
    def mean_steps(self) -> float:
        return self._mean([e.steps for e in self.episodes])

    def rate(self, reason: str) -> float:
        if not self.episodes:
            return math.nan
        return sum(e.termination_reason == reason for e in self.episodes) / len(self.episodes)

    @property
    def crash_rate(self) -> float:
        return self._mean([float(e.crashed) for e in self.episodes])

    @property
    def off_road_rate(self) -> float:
        return self._mean([float(e.off_road) for e in self.episodes])

    @property
    def time_limit_rate(self) -> float:
        return self.rate("time_limit")

    def aggregates(self) -> dict[str, float]:
        return {
            "episodes": self.n_episodes,
            "mean_return": self.mean_return,
            "std_return": self.std_return,
            "mean_survival_s": self.mean_survival_s,
            "mean_steps": self.mean_steps,
            "crash_rate": self.crash_rate,
            "off_road_rate": self.off_road_rate,
            "time_limit_rate": self.time_limit_rate,
        }

    def to_dict(self) -> dict[str, Any]:
        return {
            "scenario": self.scenario,
            "policy_frequency": self.policy_frequency,
            "deterministic": self.deterministic,
            "timesteps": self.timesteps,
            "seeds": [e.seed for e in self.episodes],
            **self.aggregates(),
            "per_episode": [asdict(e) for e in self.episodes],
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Evaluation:
        return cls(
            scenario=d["scenario"],
            policy_frequency=d["policy_frequency"],
            deterministic=d.get("deterministic", True),
            timesteps=d.get("timesteps"),
            episodes=[EpisodeRecord(**e) for e in d.get("per_episode", [])],
        )


def eval_seeds(episodes: int, first_seed: int = EVAL_SEED_FLOOR) -> list[int]:
    """The fixed evaluation seeds: ``first_seed, first_seed + 1, ...``."""
    return [first_seed + i for i in range(episodes)]


def termination_reason(info: Mapping[str, Any], terminated: bool, truncated: bool) -> str:
    """Why an episode ended: the env's ``termination_reason``, else crash, time limit or other."""
    reason = info.get("termination_reason")
    if reason:
        return str(reason)
    if info.get("crashed"):
        return "crash"
    if truncated and not terminated:
        return "time_limit"
    return "other"


def run_episode(model: Any, env: Any, seed: int, policy_frequency: float, deterministic: bool = True) -> EpisodeRecord:
    """Play one episode of ``env`` (a gymnasium env, not vectorised) with ``model.predict``."""
    obs, info = env.reset(seed=int(seed))
    total, steps = 0.0, 0
    terminated = truncated = False
    while not (terminated or truncated):
        action, _ = model.predict(obs, deterministic=deterministic)
        obs, reward, terminated, truncated, info = env.step(action)
        total += float(reward)
        steps += 1
    reason = termination_reason(info, terminated, truncated)
    return EpisodeRecord(
        seed=int(seed),
        steps=steps,
        survival_s=steps / policy_frequency,
        episode_return=total,
        termination_reason=reason,
        crashed=bool(info.get("crashed", reason == "crash")),
        off_road=reason == "off_road",
    )


def observation_space(config: Any) -> Any:
    """The observation space of a :class:`~drivefx_core.config.Config`'s scenario and env settings."""
    env = make_env(config.env.scenario, **env_options(config.env.stack_size, config.env.config))
    try:
        return env.observation_space
    finally:
        env.close()


def env_options(stack_size: int | None = None, config: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """``make_env``/``make_vec_env`` keyword options from the ``env`` config section."""
    out: dict[str, Any] = {}
    if stack_size is not None:
        out["stack_size"] = stack_size
    if config:
        out["config"] = dict(config)
    return out


def evaluate(
    model: Any,
    scenario: Any = "paper",
    episodes: int = 10,
    seeds: Sequence[int] | None = None,
    *,
    env: Any = None,
    env_options: Mapping[str, Any] | None = None,
    deterministic: bool = True,
    on_episode: Callable[[EpisodeRecord], None] | None = None,
) -> Evaluation:
    """Run ``episodes`` races of ``scenario`` with ``model`` and measure them.

    :param model: anything with SB3's ``predict(obs, deterministic=...)``.
    :param scenario: a scenario name or :class:`~drivefx_core.scenarios.Scenario`.
    :param episodes: number of races (ignored when ``seeds`` is given).
    :param seeds: reset seeds, one per race; default ``1_000_000 + i``.
    :param env: an env to reuse (built with ``make_env(scenario, **env_options)`` otherwise).
    :param env_options: ``make_env`` options (``stack_size``, ``config``) the model was trained with.
    :param deterministic: deterministic actions (the default, as in the paper's races).
    :param on_episode: called with each episode's record as it ends (progress bars).
    """
    sc = get_scenario(scenario) if isinstance(scenario, str) else scenario
    if seeds is None:
        if int(episodes) < 1:
            raise not_positive_int("episodes", episodes)
        seeds = eval_seeds(int(episodes))
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ConfigError("evaluate needs at least one episode seed.")
    own_env = env is None
    if own_env:
        env = make_env(sc.name, **dict(env_options or {}))
    freq = policy_frequency(env, sc)
    try:
        records = []
        for s in seeds:
            records.append(run_episode(model, env, s, freq, deterministic))
            if on_episode is not None:
                on_episode(records[-1])
    finally:
        if own_env:
            env.close()
    return Evaluation(
        scenario=sc.name,
        policy_frequency=freq,
        deterministic=deterministic,
        episodes=records,
        timesteps=getattr(model, "num_timesteps", None),
    )


def policy_frequency(env: Any, scenario: Any) -> float:
    """Steps per second: the env's own config if it has one (overrides apply), else the scenario's."""
    try:
        cfg = env.unwrapped.config
        return float(cfg["policy_frequency"])
    except (AttributeError, KeyError, TypeError):
        return float(scenario.policy_frequency)
