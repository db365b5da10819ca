"""RolloutCastCache: bf16 weight casts kept for a rollout change nothing PPO computes.

Real SB3 PPO with a bf16 extractor trains two iterations (so the second rollout
follows an update) with and without the cache: every parameter must be equal. A
cache deliberately held across the updates must change them (so the comparison
can fail), and the cache must be held during rollouts and released after.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback

from drivefx_core import policy_kwargs
from drivefx_core.castcache import RolloutCastCache, uses_bf16


class NoisyImageEnv(gym.Env):
    """64x64 grey frames from a seeded generator, reward for steering towards 0.3, 8-step episodes."""

    observation_space = gym.spaces.Box(0, 255, (1, 64, 64), np.uint8)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self._obs(), {}

    def _obs(self):
        return self.np_random.integers(0, 256, self.observation_space.shape, dtype=np.uint8)

    def step(self, action):
        self.t += 1
        return self._obs(), float(-abs(action[0] - 0.3)), self.t >= 8, False, {}


class HeldThroughout(BaseCallback):
    """The wrong way: the cast cache held across the updates too (stale bf16 weights)."""

    def _on_training_start(self) -> None:
        self.ctx = torch.autocast("cpu", enabled=False)
        self.ctx.__enter__()

    def _on_step(self) -> bool:
        return True

    def _on_training_end(self) -> None:
        self.ctx.__exit__(None, None, None)


class Probe(BaseCallback):
    """Records whether the cache callback holds during rollout steps."""

    def __init__(self, cache: RolloutCastCache) -> None:
        super().__init__()
        self.cache, self.seen = cache, []

    def _on_step(self) -> bool:
        self.seen.append(self.cache.holding)
        return True


def train(callbacks) -> dict[str, torch.Tensor]:
    torch.manual_seed(0)
    model = PPO("CnnPolicy", NoisyImageEnv(), n_steps=32, batch_size=16, n_epochs=2, seed=0, device="cpu",
                verbose=0, policy_kwargs=policy_kwargs("nature_cnn", features_dim=32, precision="bf16"))
    model.learn(total_timesteps=64, callback=callbacks)
    return {k: v.detach().clone() for k, v in model.policy.state_dict().items()}


@pytest.fixture(scope="module")
def plain():
    return train([])


def test_the_cache_changes_no_parameter(plain):
    cache = RolloutCastCache()
    probe = Probe(cache)
    cached = train([cache, probe])
    assert plain.keys() == cached.keys()
    assert all(torch.equal(plain[k], cached[k]) for k in plain), "the cast cache changed training"
    assert probe.seen and all(probe.seen), "the cache was not held during the rollout steps"
    assert not cache.holding  # released at the rollout's end


def test_a_cache_held_across_updates_would_be_caught(plain):
    stale = train([HeldThroughout()])
    assert any(not torch.equal(plain[k], stale[k]) for k in plain)


def test_fp32_extractors_hold_nothing():
    model = PPO("CnnPolicy", NoisyImageEnv(), n_steps=8, batch_size=8, n_epochs=1, device="cpu",
                policy_kwargs=policy_kwargs("nature_cnn", features_dim=32))
    assert not uses_bf16(model)
    cache = RolloutCastCache()
    probe = Probe(cache)
    model.learn(total_timesteps=8, callback=[cache, probe])
    assert probe.seen and not any(probe.seen)


def test_precision_is_the_resolved_setting_once_decided():
    from drivefx_core.extractor import DrivefxExtractor

    space = NoisyImageEnv.observation_space
    bf16 = DrivefxExtractor(space, extractor="nature_cnn", features_dim=32, precision="bf16")
    assert bf16.precision == "bf16"
    bf16(torch.zeros(1, *space.shape))
    assert bf16.precision == bf16.speed_settings["precision"] == "bf16"
    assert DrivefxExtractor(space, extractor="nature_cnn", features_dim=32).precision == "fp32"
    assert DrivefxExtractor(space, extractor="nature_cnn", features_dim=32, precision="auto").precision == "auto"
