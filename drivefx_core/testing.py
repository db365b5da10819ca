"""The contract-test kit: what every extractor must do to work inside PPO.

Use it in a plugin's own tests::

    from drivefx_core.testing import check_extractor

    def test_my_extractor():
        check_extractor("my_extractor")

Each check raises ``AssertionError`` with a message that names the extractor,
the check and what went wrong.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.envs import FakeImageEnv

from drivefx_core.extractor import DrivefxExtractor, loading_saved_model, policy_kwargs
from drivefx_core.registry import get_registry
from drivefx_core.spec import ExtractorSpec

CONTRACT_SHAPES: tuple[tuple[int, int, int], ...] = ((1, 150, 150), (4, 150, 150))


@dataclass
class ContractReport:
    """What :func:`check_extractor` verified."""

    name: str
    passed: list[str] = field(default_factory=list)


def _space(shape: tuple[int, int, int]) -> gym.spaces.Box:
    return gym.spaces.Box(0, 255, shape, np.uint8)


def _fail(name: str, check: str, why: str) -> AssertionError:
    return AssertionError(f"extractor {name!r} fails '{check}': {why}")


def _check_forward(name: str, shape, features_dim: int, kwargs: dict[str, Any]) -> None:
    torch.manual_seed(0)
    ext = DrivefxExtractor(_space(shape), extractor=name, features_dim=features_dim, **kwargs)
    x = torch.as_tensor(np.stack([_space(shape).sample() for _ in range(3)])).float() / 255.0
    ext.train()
    out = ext(x)
    if tuple(out.shape) != (3, features_dim):
        raise _fail(name, f"output shape {shape}", f"got {tuple(out.shape)}, want (3, {features_dim})")
    if not torch.isfinite(out).all():
        raise _fail(name, f"finite output {shape}", "output has NaN or inf")
    # a random-weight cost whose gradient touches every output feature
    (out * torch.linspace(0.5, 1.5, features_dim)).sum().backward()
    dead = [n for n, p in ext.named_parameters() if p.requires_grad and p.grad is None]
    if dead:
        raise _fail(name, f"gradients {shape}", f"{len(dead)} trainable parameters get no gradient, e.g. {dead[0]}")
    bad = [n for n, p in ext.named_parameters() if p.grad is not None and not torch.isfinite(p.grad).all()]
    if bad:
        raise _fail(name, f"gradients {shape}", f"non-finite gradient in {bad[0]}")
    ext.eval()
    with torch.no_grad():
        batched = ext(x)
        single = torch.cat([ext(x[i : i + 1]) for i in range(3)])
    if not torch.allclose(batched, single, rtol=1e-4, atol=1e-5):
        err = (batched - single).abs().max().item()
        raise _fail(name, f"batch-1 vs batch-N {shape}", f"outputs differ by up to {err:.3g} in eval mode")


def _check_ppo(name: str, features_dim: int, kwargs: dict[str, Any], workdir: Path) -> None:
    env = FakeImageEnv(action_dim=1, screen_height=150, screen_width=150, n_channels=1,
                       discrete=False, channel_first=True)
    model = PPO(
        "CnnPolicy", env, n_steps=32, batch_size=16, n_epochs=1, seed=0, device="cpu",
        policy_kwargs=policy_kwargs(name, features_dim=features_dim, **kwargs),
    )
    model.learn(total_timesteps=32)
    if model.num_timesteps < 32:
        raise _fail(name, "PPO learn", f"stopped at {model.num_timesteps} steps")
    path = workdir / f"{name.replace('/', '_')}.zip"
    model.save(path)
    with loading_saved_model():
        loaded = PPO.load(path, env=env, device="cpu")
    obs = np.stack([env.observation_space.sample() for _ in range(4)])
    a1, _ = model.predict(obs, deterministic=True)
    a2, _ = loaded.predict(obs, deterministic=True)
    if not np.allclose(a1, a2, atol=1e-6):
        raise _fail(name, "save/load round trip", f"deterministic actions differ: {a1.ravel()} vs {a2.ravel()}")


def check_extractor(
    name_or_spec: str | ExtractorSpec,
    *,
    features_dim: int = 64,
    ppo: bool = True,
    **extractor_kwargs: Any,
) -> ContractReport:
    """Run the contract on one registered extractor (or a spec registered beforehand).

    Checks: it builds on (1, 150, 150) and (4, 150, 150); outputs are
    ``(B, features_dim)`` and finite; gradients reach every trainable parameter;
    batch-1 and batch-N forwards agree in eval mode; a short PPO learn on a fake
    image env runs; a save/load round trip gives identical deterministic actions.
    """
    name = name_or_spec.name if isinstance(name_or_spec, ExtractorSpec) else name_or_spec
    get_registry().get(name)  # unknown names fail here, with suggestions
    report = ContractReport(name)
    for shape in CONTRACT_SHAPES:
        _check_forward(name, shape, features_dim, extractor_kwargs)
        report.passed.append(f"forward/backward/batch {shape}")
    if ppo:
        with tempfile.TemporaryDirectory() as tmp:
            _check_ppo(name, features_dim, extractor_kwargs, Path(tmp))
        report.passed.append("ppo learn + save/load")
    return report
