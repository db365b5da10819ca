"""Baselines of a study: what a trained arm must beat, on the study's own evaluation races.

Three reference policies, each evaluated like an arm (same scenario, env settings,
evaluation seeds and :func:`drivefx_core.evaluation.evaluate`):

* ``untrained``: each trial's own network at step 0, evaluated by the trial before it
  learns (``<trial>/evaluation_untrained.json``, see :func:`evaluate_untrained`); one
  row per arm, one per-seed score per trial, as for the trained arm.
* ``random``: steering drawn uniformly in [-1, 1] every step, one random stream per
  study seed (``numpy.random.default_rng(seed)``), so it has as many per-seed scores as
  an arm.
* ``lane_keeper``: a scripted controller on the privileged true state (never the
  image): ``steer = clip(1.2 * heading error to the lane 5 m ahead - 0.25 * lateral
  offset, -1, 1)``. It follows the centre of the lane it is in and never overtakes, so
  it crashes into a slower car ahead: a network that survives longer learned more than
  lane keeping. Deterministic: one run, the same for every seed.

The random and lane-keeper evaluations are cached in ``<study>/baselines.json`` with
the settings they depend on; a study rerun or a report reuses them and recomputes
only when those settings changed (e.g. more evaluation episodes).
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from drivefx_core.config import Config
from drivefx_core.errors import ConfigError, first_line
from drivefx_core.evaluation import Evaluation, env_options, eval_seeds, evaluate
from drivefx_core.provenance import atomic_write_json, fingerprint, now_iso, read_json
from drivefx_core.scenarios import make_env
from drivefx_core.trialfolder import UNTRAINED_FILE, TrialFolder  # noqa: F401  (re-exported)

BASELINES_FILE = "baselines.json"
BASELINES_FORMAT = 1
#: scripted baselines computed at study level, in table order
SCRIPTED = ("random", "lane_keeper")
LABELS = {"random": "random steering", "lane_keeper": "lane keeper (true state)"}
LOOKAHEAD_M = 5.0
HEADING_GAIN = 1.2
LATERAL_GAIN = 0.25


class RandomSteering:
    """Uniform random actions in the action space's bounds (SB3 ``predict`` interface)."""

    def __init__(self, action_space: Any, seed: int) -> None:
        if not hasattr(action_space, "low"):
            raise ConfigError(f"the random-steering baseline needs a continuous (Box) action space, got "
                              f"{action_space}; it is defined for steering scenarios such as paper.")
        self.low = np.asarray(action_space.low, dtype=np.float32)
        self.high = np.asarray(action_space.high, dtype=np.float32)
        self.rng = np.random.default_rng(int(seed))

    def predict(self, obs: Any, deterministic: bool = True) -> tuple[np.ndarray, None]:
        del obs, deterministic  # random by definition
        return self.rng.uniform(self.low, self.high).astype(np.float32), None


class LaneKeeper:
    """Steer along the centre of the ego's current lane, from the simulator's true state.

    Reads ``env.unwrapped.vehicle`` (position, heading, closest lane) at every step;
    the observation is ignored. Only for steering-only continuous actions in [-1, 1]
    (the paper scenario): the command is the normalised action, clipped.
    """

    def __init__(self, env: Any, lookahead_m: float = LOOKAHEAD_M, heading_gain: float = HEADING_GAIN,
                 lateral_gain: float = LATERAL_GAIN) -> None:
        shape = getattr(env.action_space, "shape", None)
        if shape != (1,):
            raise ConfigError(
                f"the lane-keeper baseline needs a steering-only action (shape (1,)), got {shape}; "
                "it is defined for the paper scenario's continuous steering."
            )
        self.env = env
        self.lookahead_m, self.heading_gain, self.lateral_gain = lookahead_m, heading_gain, lateral_gain

    def action(self) -> float:
        """The normalised steering command for the current state."""
        v = self.env.unwrapped.vehicle
        lane = v.lane
        s, lateral = lane.local_coordinates(v.position)
        target = lane.heading_at(s + self.lookahead_m)
        error = (target - v.heading + math.pi) % (2 * math.pi) - math.pi  # wrapped to [-pi, pi)
        return float(np.clip(self.heading_gain * error - self.lateral_gain * lateral, -1.0, 1.0))

    def predict(self, obs: Any, deterministic: bool = True) -> tuple[np.ndarray, None]:
        del obs, deterministic
        return np.array([self.action()], dtype=np.float32), None


# -- evaluation ---------------------------------------------------------------------------


def _eval_seed_list(config: Mapping[str, Any]) -> list[int]:
    cfg = Config.from_dict(dict(config))
    return eval_seeds(cfg.eval.episodes, cfg.eval.first_seed)


def _env_and_seeds(config: Mapping[str, Any]) -> tuple[Any, list[int], bool, str]:
    cfg = Config.from_dict(dict(config))
    env = make_env(cfg.env.scenario, **env_options(cfg.env.stack_size, cfg.env.config))
    return env, eval_seeds(cfg.eval.episodes, cfg.eval.first_seed), cfg.eval.deterministic, cfg.env.scenario


def evaluate_baseline(name: str, config: Mapping[str, Any], seed: int = 0,
                      on_episode: Any = None) -> dict[str, Any]:
    """Evaluate the scripted baseline ``name`` (``random``/``lane_keeper``) on the eval races.

    :param config: a study's (resolved) config dict: scenario, env settings, eval seeds.
    :param seed: the random stream of ``random`` (ignored by the deterministic lane keeper).
    Returns :meth:`Evaluation.to_dict` plus ``baseline`` and ``seed``.
    """
    if name not in SCRIPTED:
        raise ConfigError(f"unknown baseline {name!r}; choose one of: {', '.join(SCRIPTED)}.")
    env, seeds, deterministic, scenario = _env_and_seeds(config)
    try:
        policy = RandomSteering(env.action_space, seed) if name == "random" else LaneKeeper(env)
        ev = evaluate(policy, scenario, seeds=seeds, env=env, deterministic=deterministic,
                      on_episode=on_episode)
    finally:
        env.close()
    return {**ev.to_dict(), "baseline": name, "seed": int(seed)}


def evaluate_untrained(model: Any, trial_out: str | Path, config: Mapping[str, Any], env: Any,
                       on_episode: Any = None) -> dict[str, Any]:
    """Evaluate a trial's network before it learns; write ``<trial>/evaluation_untrained.json``.

    Called by the trial on a fresh start (never on resume: the step-0 weights are gone),
    with its own eval env and the final evaluation's seeds and action mode. Deterministic
    actions draw no random numbers, so training afterwards is unchanged.
    """
    cfg = Config.from_dict(dict(config))
    ev = evaluate(model, cfg.env.scenario, seeds=eval_seeds(cfg.eval.episodes, cfg.eval.first_seed),
                  env=env, deterministic=cfg.eval.deterministic, on_episode=on_episode)
    record = {**ev.to_dict(), "timesteps": 0, "baseline": "untrained"}
    TrialFolder(trial_out).write_untrained(record)
    return record


def prefix_aggregates(record: Mapping[str, Any], episodes: int) -> dict[str, float]:
    """Aggregates of the first ``episodes`` episodes of an evaluation dict (periodic-eval seeds)."""
    ev = Evaluation.from_dict(record)
    ev.episodes = ev.episodes[: max(1, int(episodes))]
    return ev.aggregates()


# -- the study cache ------------------------------------------------------------------------


def baseline_settings(config: Mapping[str, Any]) -> dict[str, Any]:
    """What the scripted baselines depend on: scenario, env settings, evaluation races."""
    env = dict(config.get("env") or {})
    ev = dict(config.get("eval") or {})
    return {"format": BASELINES_FORMAT, "env": env,
            "eval": {k: ev.get(k) for k in ("episodes", "first_seed", "deterministic")},
            "gains": [LOOKAHEAD_M, HEADING_GAIN, LATERAL_GAIN]}


def ensure_baselines(study: str | Path, log: Any = None, on_episode: Any = None) -> dict[str, Any]:
    """Compute (or reuse) the scripted baselines of a study; returns ``baselines.json``'s dict.

    ``random`` is evaluated once per study seed, ``lane_keeper`` once. Entries already
    cached with the same settings are kept, so an interrupted or extended study only
    computes what is new. ``on_episode(done, total)``: episodes computed so far of those
    to compute (first called with 0 before any runs; progress bars).
    """
    study = Path(study)
    record = read_json(study / "study.json") or {}
    config = record.get("config") or {}
    settings = baseline_settings(config)
    fp = fingerprint(settings)
    path = study / BASELINES_FILE
    cache = read_json(path)
    if not isinstance(cache, dict) or cache.get("settings_fingerprint") != fp \
            or not isinstance(cache.get("runs") or {}, dict):
        cache = {}  # damaged or from other settings: computed again (a cache, nothing is lost)
    runs: dict[str, dict[str, Any]] = {k: v for k, v in (cache.get("runs") or {}).items()
                                       if isinstance(v, dict)}
    wanted = [("random", int(s)) for s in record.get("seeds", [])] + [("lane_keeper", 0)]
    per_run = len(_eval_seed_list(config))
    todo = sum(f"{name}/{seed}" not in runs for name, seed in wanted) * per_run
    done = [0]

    def episode(*_args: Any) -> None:
        done[0] += 1
        on_episode(done[0], todo)

    if on_episode is not None and todo:
        on_episode(0, todo)
    for name, seed in wanted:
        key = f"{name}/{seed}"
        if key in runs:
            continue
        if log:
            log(f"baseline {LABELS[name]}" + (f" (random stream {seed})" if name == "random" else ""))
        try:
            runs[key] = evaluate_baseline(name, config, seed, episode if on_episode is not None else None)
        except Exception as exc:  # e.g. a scenario without steering: recorded, not retried
            first = first_line(exc)
            runs[key] = {"baseline": name, "seed": seed, "error": f"{type(exc).__name__}: {first}"}
        cache = {"format": BASELINES_FORMAT, "updated": now_iso(), "settings_fingerprint": fp,
                 "settings": settings, "runs": runs}
        atomic_write_json(path, cache)  # after each run: an interruption keeps what is done
    return cache


def read_baselines(study: str | Path) -> dict[str, dict[int, dict[str, Any]]]:
    """Scripted baselines cached in the study: name -> {seed: evaluation dict} (no computing)."""
    cache = read_json(Path(study) / BASELINES_FILE)
    runs = cache.get("runs") if isinstance(cache, dict) else None
    out: dict[str, dict[int, dict[str, Any]]] = {}
    for key, ev in (runs.items() if isinstance(runs, dict) else ()):
        name, _, seed = str(key).partition("/")
        if seed.isdigit() and isinstance(ev, dict):  # a damaged cache entry is computed again
            out.setdefault(name, {})[int(seed)] = ev
    return out


def episode_mean(ev: Mapping[str, Any], key: str) -> float:
    """Mean of ``per_episode[key]`` of an evaluation dict (``nan`` without episodes)."""
    vals = [float(e[key]) for e in ev.get("per_episode") or [] if e.get(key) is not None]
    return float(statistics.fmean(vals)) if vals else math.nan


def paired_improvement(trained: Mapping[int, float], untrained: Mapping[int, float], reps: int = 2000,
                       seed: int = 0) -> dict[str, Any]:
    """Trained minus untrained, paired by trial seed: mean difference with a 95% bootstrap CI,
    and the ratio of the means (``trained / untrained``)."""
    common = sorted(set(trained) & set(untrained))
    if not common:
        return {"n": 0, "difference": None, "ci95": None, "ratio": None}
    d = np.array([trained[s] - untrained[s] for s in common], dtype=float)
    mu_u = float(np.mean([untrained[s] for s in common]))
    mu_t = float(np.mean([trained[s] for s in common]))
    ci = None
    if len(d) > 1:
        rng = np.random.RandomState(seed)
        means = d[rng.randint(0, len(d), size=(int(reps), len(d)))].mean(axis=1)
        ci = [float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))]
    return {"n": len(common), "difference": float(d.mean()), "ci95": ci,
            "ratio": mu_t / mu_u if mu_u > 0 else None}


__all__ = [
    "BASELINES_FILE",
    "LABELS",
    "SCRIPTED",
    "UNTRAINED_FILE",
    "LaneKeeper",
    "RandomSteering",
    "baseline_settings",
    "ensure_baselines",
    "episode_mean",
    "evaluate_baseline",
    "evaluate_untrained",
    "paired_improvement",
    "prefix_aggregates",
    "read_baselines",
]
