"""evaluate(): survival time, returns and end reasons on the real paper scenario."""

from __future__ import annotations

import math

import pytest

from drivefx_core.errors import ConfigError
from drivefx_core.evaluation import Evaluation, eval_seeds, evaluate
from drivefx_core.scenarios import TERMINATION_REASONS, get_scenario, make_env

SMALL = {"config": {"duration": 2, "observation": {"observation_shape": [64, 64]}}}


@pytest.fixture(scope="module")
def model():
    """A real (untrained) PPO with a drivefx extractor on the small paper scenario."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv

    from drivefx_core import policy_kwargs

    env = DummyVecEnv([lambda: make_env("paper", **SMALL)])
    m = PPO("CnnPolicy", env, n_steps=16, batch_size=16, seed=0,
            policy_kwargs=policy_kwargs("nature_cnn", features_dim=16))
    yield m
    env.close()


def test_evaluate_measures_each_episode(model):
    ev = evaluate(model, "paper", episodes=3, env_options=SMALL)
    assert isinstance(ev, Evaluation) and ev.n_episodes == 3
    assert [e.seed for e in ev.episodes] == [1_000_000, 1_000_001, 1_000_002] == eval_seeds(3)
    freq = get_scenario("paper").policy_frequency
    assert ev.policy_frequency == freq
    for e in ev.episodes:
        assert e.termination_reason in TERMINATION_REASONS
        assert 1 <= e.steps <= 2 * freq  # 2 s episodes
        assert e.survival_s == pytest.approx(e.steps / freq)
        if e.termination_reason == "time_limit":
            assert e.survival_s == pytest.approx(2.0)
        assert e.off_road == (e.termination_reason == "off_road")
        assert math.isfinite(e.episode_return)
    assert ev.mean_return == pytest.approx(sum(e.episode_return for e in ev.episodes) / 3)
    assert ev.mean_survival_s == pytest.approx(sum(e.survival_s for e in ev.episodes) / 3)
    assert ev.crash_rate == pytest.approx(sum(e.crashed for e in ev.episodes) / 3)
    assert ev.off_road_rate + ev.time_limit_rate + ev.rate("crash") <= 1.0 + 1e-9


def test_evaluation_is_deterministic_and_round_trips(model):
    env = make_env("paper", **SMALL)
    try:
        a = evaluate(model, "paper", seeds=[1_000_000, 1_000_001], env=env)
        b = evaluate(model, get_scenario("paper"), seeds=[1_000_000, 1_000_001], env=env)
    finally:
        env.close()
    assert a.episodes == b.episodes  # same seeds, deterministic actions: the same races
    d = a.to_dict()
    assert d["mean_return"] == a.mean_return and len(d["per_episode"]) == 2
    assert Evaluation.from_dict(d).episodes == a.episodes


def test_episode_return_is_the_sum_of_rewards(model):
    env = make_env("paper", **SMALL)
    try:
        obs, _ = env.reset(seed=1_000_000)
        total, done = 0.0, False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, r, term, trunc, _ = env.step(action)
            total += float(r)
            done = term or trunc
        ev = evaluate(model, "paper", seeds=[1_000_000], env=env)
    finally:
        env.close()
    assert ev.episodes[0].episode_return == pytest.approx(total)


def test_bad_arguments(model):
    with pytest.raises(ConfigError):
        evaluate(model, "paper", episodes=0)
    from drivefx_core.errors import UnknownNameError

    with pytest.raises(UnknownNameError, match="Did you mean"):
        evaluate(model, "papr", episodes=1)
