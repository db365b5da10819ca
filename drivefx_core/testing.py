"""The contract-test kit: what every extractor must do to work inside PPO.

Use it in a plugin's own tests::

    from drivefx_core.testing import check_extractor

    def test_my_extractor():
        check_extractor("my_extractor")

Each check raises ``AssertionError`` with a message that names the extractor,
the check and what went wrong. :func:`run_contract` runs every check and
returns one :class:`CheckResult` each (pass/fail, time, message) instead of
stopping at the first failure: ``drivefx check`` and the pytest plugin
(``pytest --drivefx-contract``, see :mod:`drivefx_pytest`) use it.
"""

from __future__ import annotations

import tempfile
import time
import traceback
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.envs import FakeImageEnv

from drivefx_core.extractor import (
    DrivefxExtractor,
    calibrate_norm,
    loading_saved_model,
    policy_kwargs,
)
from drivefx_core.options import PAPER_OBS_SHAPE
from drivefx_core.registry import get_registry
from drivefx_core.spec import ExtractorSpec

CONTRACT_SHAPES: tuple[tuple[int, int, int], ...] = (PAPER_OBS_SHAPE, (4, *PAPER_OBS_SHAPE[1:]))
PPO_CHECK = "ppo learn + save/load"
#: sees distinct real frames and every layer gets gradient (:mod:`drivefx_core.signalcheck`)
SIGNAL_CHECK = "signal on paper frames"


def forward_check(shape: tuple[int, int, int]) -> str:
    """The name of the forward/backward/batch check on ``shape``."""
    return f"forward/backward/batch {shape}"


def contract_checks(ppo: bool = True) -> list[str]:
    """The names of the contract's checks, in the order they run."""
    return [forward_check(s) for s in CONTRACT_SHAPES] + [SIGNAL_CHECK] + ([PPO_CHECK] if ppo else [])


@dataclass
class CheckResult:
    """One check of :func:`run_contract` on one extractor."""

    extractor: str
    check: str
    passed: bool
    seconds: float
    #: the one-line failure (``extractor 'x' fails 'gradients (1, 150, 150)': ...``), or ""
    message: str = ""
    #: ``file:line in function`` where an exception other than the kit's own was raised
    raised_at: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {"check": self.check, "passed": self.passed, "seconds": round(self.seconds, 3),
                "message": self.message, "raised_at": self.raised_at}


@dataclass
class ContractReport:
    """What :func:`check_extractor` verified."""

    name: str
    passed: list[str] = field(default_factory=list)


#: batch-1 vs batch-N forwards must agree to this fraction of the largest output feature
BATCH_AGREEMENT_RTOL = 1e-3


def _space(shape: tuple[int, int, int]) -> gym.spaces.Box:
    return gym.spaces.Box(0, 255, shape, np.uint8)


def _fail(name: str, check: str, why: str) -> AssertionError:
    return AssertionError(f"extractor {name!r} fails '{check}': {why}")


def _check_forward(name: str, shape, features_dim: int, kwargs: dict[str, Any]) -> None:
    torch.manual_seed(0)
    ext = DrivefxExtractor(_space(shape), extractor=name, features_dim=features_dim, **kwargs)
    raw = np.stack([_space(shape).sample() for _ in range(3)])
    calibrate_norm(ext, raw)  # norm=calibrate (the default): statistics first, as a trial does
    x = torch.as_tensor(raw).float() / 255.0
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
    # Tolerance relative to the output's size, not element by element: batch 1 and batch 3 run
    # different convolution kernels whose float32 sums differ by ~1e-5 to 1e-4 of the largest
    # feature (measured: 0.0133 on a pretrained MobileNet whose features reach 339, and 3e-5 on
    # a feature near 0 that an element-wise rtol failed). An extractor that mixes samples (batch
    # statistics in eval mode, a reshape across the batch) is off by the features' own size.
    err = (batched - single).abs().max().item()
    scale = batched.abs().max().item()
    if not err <= BATCH_AGREEMENT_RTOL * scale + 1e-6:
        raise _fail(name, f"batch-1 vs batch-N {shape}",
                    f"outputs differ by up to {err:.3g} in eval mode ({err / max(scale, 1e-12):.2g} of the "
                    f"largest feature, {scale:.3g}; tolerated {BATCH_AGREEMENT_RTOL:g}): does forward mix the "
                    "samples of a batch?")


def _check_ppo(name: str, features_dim: int, kwargs: dict[str, Any], workdir: Path) -> None:
    channels, height, width = PAPER_OBS_SHAPE
    env = FakeImageEnv(action_dim=1, screen_height=height, screen_width=width, n_channels=channels,
                       discrete=False, channel_first=True)
    model = PPO(
        "CnnPolicy", env, n_steps=32, batch_size=16, n_epochs=1, seed=0, device="cpu",
        policy_kwargs=policy_kwargs(name, features_dim=features_dim, **kwargs),
    )
    calibrate_norm(model, np.stack([env.observation_space.sample() for _ in range(16)]))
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


def _check_signal(name: str, features_dim: int, kwargs: dict[str, Any]) -> None:
    from drivefx_core.signalcheck import BlindExtractorError, check_signal

    try:
        check_signal(name, dict(kwargs, features_dim=features_dim), scenario="paper")
    except BlindExtractorError as exc:
        raise _fail(name, SIGNAL_CHECK, str(exc)) from None


def _checks(
    name: str, features_dim: int, ppo: bool, kwargs: dict[str, Any]
) -> list[tuple[str, Callable[[], None]]]:
    checks: list[tuple[str, Callable[[], None]]] = [
        (forward_check(shape), lambda shape=shape: _check_forward(name, shape, features_dim, kwargs))
        for shape in CONTRACT_SHAPES
    ]
    checks.append((SIGNAL_CHECK, lambda: _check_signal(name, features_dim, kwargs)))
    if ppo:
        def run_ppo() -> None:
            with tempfile.TemporaryDirectory() as tmp:
                _check_ppo(name, features_dim, kwargs, Path(tmp))

        checks.append((PPO_CHECK, run_ppo))
    return checks


def _where(exc: BaseException) -> str:
    frames = traceback.extract_tb(exc.__traceback__)
    if not frames:
        return ""
    last = frames[-1]
    return f"{last.filename}:{last.lineno} in {last.name}"


def iter_contract(
    name_or_spec: str | ExtractorSpec,
    *,
    features_dim: int = 64,
    ppo: bool = True,
    **extractor_kwargs: Any,
) -> Iterator[CheckResult]:
    """Run the contract's checks on one extractor, yielding a :class:`CheckResult` per check.

    A failing check does not stop the next (they are independent). An
    exception other than the kit's ``AssertionError`` (a bug in the plugin's
    factory, say) fails its check with ``TypeName: message`` and where it was
    raised. Unknown, duplicate and broken names raise the registry's
    :class:`~drivefx_core.errors.DrivefxError` before any check runs.
    """
    name = name_or_spec.name if isinstance(name_or_spec, ExtractorSpec) else name_or_spec
    get_registry().get(name)  # unknown names fail here, with suggestions
    for check, run in _checks(name, features_dim, ppo, extractor_kwargs):
        start = time.perf_counter()
        try:
            run()
        except AssertionError as exc:
            yield CheckResult(name, check, False, time.perf_counter() - start, str(exc))
        except Exception as exc:  # the plugin's code raised: report it as this check's failure
            why = f"{type(exc).__name__}: {exc}"
            yield CheckResult(name, check, False, time.perf_counter() - start,
                              str(_fail(name, check, why)), _where(exc))
        else:
            yield CheckResult(name, check, True, time.perf_counter() - start)


def run_contract(
    name_or_spec: str | ExtractorSpec,
    *,
    features_dim: int = 64,
    ppo: bool = True,
    **extractor_kwargs: Any,
) -> list[CheckResult]:
    """Every check of :func:`iter_contract`, as a list."""
    return list(iter_contract(name_or_spec, features_dim=features_dim, ppo=ppo, **extractor_kwargs))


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
    batch-1 and batch-N forwards agree in eval mode; built as PPO builds it, it
    gives distinct features for 64 real ``paper`` frames in both modes and every
    layer gets a gradient that is not negligible against its weights (the signal
    check, :mod:`drivefx_core.signalcheck`); a short PPO learn on a fake image env
    runs; a save/load round trip gives identical deterministic actions.
    Raises ``AssertionError`` at the first failing check, with its message;
    exceptions the plugin's own code raises propagate unchanged.
    """
    name = name_or_spec.name if isinstance(name_or_spec, ExtractorSpec) else name_or_spec
    get_registry().get(name)  # unknown names fail here, with suggestions
    report = ContractReport(name)
    for check, run in _checks(name, features_dim, ppo, extractor_kwargs):
        run()
        report.passed.append(check)
    return report
