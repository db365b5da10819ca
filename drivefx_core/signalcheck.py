"""The signal check: can an extractor see, and can it learn, as PPO builds it?

A network that gives the same features for every frame, or whose layers get no
gradient to speak of, cannot learn whatever the algorithm does; a comparison
that ranks it ranks drivefx's defaults, not the architecture (issue #24: a
from-scratch MobileNetV3-Small under ``norm=freeze`` gave features equal to
1e-8 across frames). :func:`measure_signal` builds the extractor exactly as PPO
does (SB3's ``ActorCriticCnnPolicy`` with drivefx's ``policy_kwargs``, so
``ortho_init`` applies, then ``norm=calibrate``'s statistics), feeds it real
frames of a scenario and measures, in both modes PPO runs the network in:

- **acting** (``set_training_mode(False)``, the rollouts) and **learning**
  (``True``, the updates): the *spread* of the features across frames, the mean
  over features of their standard deviation across frames divided by the mean
  absolute feature (0: every frame gives the same features). Under ``norm=train``
  (SB3's own BatchNorm handling) the rollouts act with running statistics that
  start at the identity and follow the batch statistics from the first update on,
  so acting is judged after the updates it takes to see (``blind_updates``: each
  update is :data:`UPDATE_FORWARDS` train-mode forwards; refused only beyond
  :data:`MAX_BLIND_UPDATES`), and the first rollout's blind acting is recorded beside
  it (``spread_first_rollout``);
- **learning**: each trainable layer's gradient norm over its weight norm under a
  random regression loss on a linear head (the mean over the frames of the
  squared error to random targets), the smallest over layers and which layer.

:func:`check_signal` compares them with :data:`MIN_SPREAD` and
:data:`MIN_GRADIENT_RATIO` and raises :class:`BlindExtractorError` naming the
extractor, the number, the threshold and the likely cause. The thresholds and
every built-in extractor's measured values are in docs/extractors.md ("The
signal check").
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from drivefx_core.errors import DrivefxError

#: Smallest feature spread across frames, in each mode. Blind networks measure
#: 1e-8 to 1e-5, networks that learn 0.03 to 2 (docs/extractors.md).
MIN_SPREAD: float = 1e-2
#: Smallest gradient norm / weight norm of any trainable layer. Blind networks
#: measure 1e-16 to 1e-7, networks that learn 3e-4 and up (docs/extractors.md).
MIN_GRADIENT_RATIO: float = 1e-5
#: Smallest mean absolute feature: the spread is relative, so features that all
#: shrink to ~0 (and tell the heads nothing) are caught here.
MIN_FEATURE_SCALE: float = 1e-4
#: Frames the check feeds (and, for ``norm=calibrate``, the statistics come from).
CHECK_FRAMES: int = 64
#: Train-mode forwards of one PPO update at the committed protocol's settings (4 epochs
#: x 8 minibatches): each moves ``norm=train``'s running statistics by the layer's
#: momentum towards the batch statistics (torchvision's MobileNetV3: 0.01, so 27% after
#: one update, 96% after ten).
UPDATE_FORWARDS: int = 32
#: ``norm=train`` fails when acting is still blind after this many updates.
MAX_BLIND_UPDATES: int = 16


class BlindExtractorError(DrivefxError):
    """An extractor that cannot see distinct frames, or a layer that gets no gradient."""


@dataclass
class SignalReport:
    """What :func:`measure_signal` measured on one extractor (JSON-able: trials record it)."""

    extractor: str
    norm: str
    frames: int
    scenario: str
    #: feature spread across frames in eval mode (acting) and train mode (learning)
    spread_acting: float
    spread_learning: float
    #: the largest difference of one feature between two frames, acting
    max_difference_acting: float
    #: the mean absolute feature, acting
    feature_scale: float
    #: the smallest gradient/weight ratio of a trainable layer, and that layer
    min_gradient_ratio: float
    min_gradient_layer: str
    #: the first trainable layer's ratio (where a vanishing signal shows first)
    first_layer_gradient_ratio: float
    has_batchnorm: bool
    layers: int
    #: layers whose gradient is exactly 0 only because a zero-initialised weight after
    #: them gates it (a residual branch's last BatchNorm scale, timm's zero_init_last):
    #: they get gradient once that weight moves, so they are not counted as dead
    gated_layers: list[str] = field(default_factory=list)
    #: ``norm=train`` only: the updates after which acting first sees (None: beyond
    #: :data:`MAX_BLIND_UPDATES`), and the first rollout's acting spread and scale, with
    #: the initial running statistics (the ``*_acting`` values are after those updates)
    blind_updates: int | None = None
    spread_first_rollout: float | None = None
    feature_scale_first_rollout: float | None = None
    #: every trainable layer's gradient/weight ratio, in module order
    gradient_ratios: dict[str, float] = field(default_factory=dict)

    @property
    def spread(self) -> float:
        """The smaller spread of the two modes."""
        return min(self.spread_acting, self.spread_learning)

    def failures(self, min_spread: float = MIN_SPREAD,
                 min_gradient_ratio: float = MIN_GRADIENT_RATIO) -> list[str]:
        """One sentence per failed threshold (empty: the extractor passes)."""
        out = []
        for mode, value in (("acting", self.spread_acting), ("learning", self.spread_learning)):
            if not value >= min_spread:
                out.append(f"its features barely differ between {self.frames} frames of "
                           f"{self.scenario!r} while {mode} (spread {value:.2g}, threshold {min_spread:g})")
        if not self.feature_scale >= MIN_FEATURE_SCALE:
            out.append(f"its features are all close to 0 (mean |feature| {self.feature_scale:.2g}, "
                       f"threshold {MIN_FEATURE_SCALE:g})")
        if not self.min_gradient_ratio >= min_gradient_ratio:
            out.append(f"layer {self.min_gradient_layer} gets a gradient {self.min_gradient_ratio:.2g} "
                       f"of its weight norm (threshold {min_gradient_ratio:g})")
        return out

    def passed(self, min_spread: float = MIN_SPREAD, min_gradient_ratio: float = MIN_GRADIENT_RATIO) -> bool:
        return not self.failures(min_spread, min_gradient_ratio)

    def likely_cause(self) -> str:
        """What usually makes a network blind or dead, given what this one holds."""
        if self.has_batchnorm and self.norm == "freeze":
            return ("likely BatchNorm frozen at its initial statistics (mean 0, variance 1) from "
                    "scratch; use norm=calibrate (statistics from the scenario's frames) or norm=group")
        if self.has_batchnorm and self.norm == "train":
            return (f"likely BatchNorm acting with running statistics that start at the identity and "
                    f"still do not see after {MAX_BLIND_UPDATES} updates (their momentum); use norm=group "
                    "or norm=calibrate")
        if self.has_batchnorm and self.norm == "calibrate":
            return "BatchNorm was calibrated, so look at the backbone's activations or input adapter"
        return ("likely vanishing activations or a dead input adapter (value range, resize); "
                "drivefx describe NAME shows the pipeline")

    def message(self, min_spread: float = MIN_SPREAD, min_gradient_ratio: float = MIN_GRADIENT_RATIO) -> str:
        """One line: the extractor, each failed number with its threshold, the likely cause."""
        fails = self.failures(min_spread, min_gradient_ratio)
        if not fails:
            return ""
        return (f"extractor {self.extractor!r} (norm={self.norm}) is blind or dead at initialisation: "
                f"{'; '.join(fails)}; {self.likely_cause()}.")

    def to_dict(self, layers: bool = False) -> dict[str, Any]:
        """The measured values (``layers``: with every layer's gradient ratio)."""
        d = asdict(self)
        if not layers:
            d.pop("gradient_ratios")
        d["thresholds"] = {"min_spread": MIN_SPREAD, "min_gradient_ratio": MIN_GRADIENT_RATIO,
                           "min_feature_scale": MIN_FEATURE_SCALE}
        d["passed"] = self.passed()
        return {k: (_round(v) if isinstance(v, float) else v) for k, v in d.items()}


def _round(x: float) -> float:
    return float(f"{x:.4g}") if math.isfinite(x) else x


def feature_spread(features: Any) -> float:
    """Mean over features of their std across the batch, over the mean absolute feature (0 if all 0)."""
    import torch

    f = features.detach().float()
    scale = f.abs().mean()
    if not torch.isfinite(scale) or scale.item() == 0.0:
        return 0.0
    return float(f.std(0, unbiased=False).mean() / scale)


def trainable_layers(module: Any) -> list[tuple[str, list[Any]]]:
    """``(name, trainable parameters)`` of every module that holds some itself, in module order."""
    layers = []
    for name, m in module.named_modules():
        params = [p for p in m.parameters(recurse=False) if p.requires_grad]
        if params:
            layers.append((name or type(m).__name__, params))
    return layers


def gradient_ratios(module: Any) -> dict[str, float]:
    """``{layer: gradient norm / weight norm}`` for every trainable layer of ``module``, from
    the gradients a backward pass left (a layer without gradient: 0; with zero weights: inf)."""
    import torch

    out: dict[str, float] = {}
    for name, params in trainable_layers(module):
        w = torch.sqrt(sum((p.detach().float() ** 2).sum() for p in params))
        g = torch.sqrt(sum((p.grad.detach().float() ** 2).sum() for p in params if p.grad is not None)
                       + torch.zeros(()))
        out[name] = float(g / w) if float(w) > 0 else float("inf")
    return out


def _zero_gates(module: Any) -> list[Any]:
    """Trainable tensors that are exactly zero (zero-initialised scales that gate a branch)."""
    return [p for p in module.parameters() if p.requires_grad and p.numel() > 1 and not p.detach().any()]


def _regression_gradients(ext: Any, x: Any) -> tuple[Any, dict[str, float]]:
    """Train-mode features of ``x`` and every layer's gradient/weight under a random regression loss."""
    import torch

    learning = ext(x)
    gen = torch.Generator().manual_seed(12345)
    head = torch.randn(learning.shape[1], 1, generator=gen) / math.sqrt(learning.shape[1])
    target = torch.randn(len(x), 1, generator=gen)
    ext.zero_grad(set_to_none=True)
    loss = ((learning.float() @ head.to(x.device) - target.to(x.device)) ** 2).mean()
    loss.backward()
    ratios = gradient_ratios(ext)
    ext.zero_grad(set_to_none=True)
    return learning.detach(), ratios


def _gated(policy: Any, x: Any, ratios: Mapping[str, float]) -> list[str]:
    """The zero-gradient layers that get gradient once the zero-initialised gates open."""
    import torch

    ext = policy.features_extractor
    zero = [n for n, r in ratios.items() if r == 0.0]
    if not zero or not _zero_gates(ext):
        return []
    opened = copy.deepcopy(ext)
    with torch.no_grad():
        for p in _zero_gates(opened):
            p.fill_(1e-2)
    _, after = _regression_gradients(opened, x)
    return [n for n in zero if after.get(n, 0.0) > 0.0]


def _acting_after_updates(policy: Any, x: Any) -> tuple[Any, int | None]:
    """``norm=train``: acting features once the running statistics have followed the batch
    statistics for the fewest updates (1 to :data:`MAX_BLIND_UPDATES`) after which acting
    passes the spread and scale thresholds; and that number (None: never within).

    The weights do not move here, so every train-mode forward of ``x`` has the same batch
    statistics ``b`` and after ``n`` forwards a running statistic is exactly
    ``r0 (1 - m)**n + b (1 - (1 - m)**n)``: computed, not iterated.
    """
    import torch

    from drivefx_core.model.norm import batchnorm_layers

    ext = policy.features_extractor
    bns = batchnorm_layers(ext)
    initial = [(m.running_mean.clone(), m.running_var.clone()) for m in bns]
    saved = [m.momentum for m in bns]
    policy.set_training_mode(True)
    with torch.no_grad():
        for m in bns:
            m.momentum = 1.0  # one forward: running statistics = this batch's
        ext(x)
    for m, mom in zip(bns, saved, strict=True):
        m.momentum = mom
    batch = [(m.running_mean.clone(), m.running_var.clone()) for m in bns]
    policy.set_training_mode(False)
    updates, acting = 1, None
    while True:
        with torch.no_grad():
            for m, (m0, v0), (mb, vb) in zip(bns, initial, batch, strict=True):
                # minus the learning forward measure_signal already ran (exact, not off by one)
                keep = (1.0 - (m.momentum if m.momentum is not None else 0.1)) ** (UPDATE_FORWARDS * updates - 1)
                m.running_mean.copy_(m0 * keep + mb * (1.0 - keep))
                m.running_var.copy_(v0 * keep + vb * (1.0 - keep))
            acting = ext(x)
        if feature_spread(acting) >= MIN_SPREAD and float(acting.abs().mean()) >= MIN_FEATURE_SCALE:
            return acting, updates
        if updates >= MAX_BLIND_UPDATES:
            return acting, None
        updates += 1


def build_as_ppo(extractor: str, obs_space: Any, extractor_kwargs: Mapping[str, Any] | None = None,
                 net_arch: Any = None) -> Any:
    """SB3's ``ActorCriticCnnPolicy`` with drivefx's ``policy_kwargs``: the network PPO trains."""
    import gymnasium as gym
    from stable_baselines3.common.policies import ActorCriticCnnPolicy

    from drivefx_core.extractor import policy_kwargs

    kwargs = dict(extractor_kwargs or {})
    fused = kwargs.pop("fused_adam", False)
    pk = policy_kwargs(extractor, net_arch=net_arch, fused_adam=bool(fused is True), **kwargs)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    return ActorCriticCnnPolicy(obs_space, action_space, lambda _: 3e-4, **pk)


def measure_signal(
    extractor: str,
    frames: np.ndarray,
    extractor_kwargs: Mapping[str, Any] | None = None,
    *,
    calibration_frames: np.ndarray | None = None,
    policy: Any = None,
    scenario: str = "paper",
    net_arch: Any = None,
    seed: int = 0,
) -> SignalReport:
    """Measure how well ``extractor`` sees ``frames`` and passes gradient, as PPO builds it.

    ``frames``: uint8 observations ``(N, C, H, W)`` of the scenario (``N >= 2``).
    ``policy``: an existing SB3 policy to measure (a trial's own network; a deep copy
    is measured, so its BatchNorm statistics and gradients are untouched); default a
    new one built like PPO's from ``extractor_kwargs`` under torch seed ``seed``, with
    ``norm=calibrate``'s statistics from ``calibration_frames`` (default ``frames``).
    The global torch RNG is restored afterwards.
    """
    import gymnasium as gym
    import torch

    from drivefx_core.extractor import DrivefxExtractor
    from drivefx_core.model.norm import has_batchnorm

    frames = np.asarray(frames)
    if frames.ndim != 4 or len(frames) < 2:
        raise ValueError(f"measure_signal needs frames (N >= 2, C, H, W), got shape {frames.shape}")
    with torch.random.fork_rng(devices=[]):
        if policy is None:
            torch.manual_seed(seed)
            space = gym.spaces.Box(0, 255, tuple(frames.shape[1:]), np.uint8)
            policy = build_as_ppo(extractor, space, extractor_kwargs, net_arch)
            from drivefx_core.extractor import calibrate_norm

            calibrate_norm(policy, frames if calibration_frames is None else calibration_frames)
        else:
            policy = copy.deepcopy(policy)
        ext = policy.features_extractor
        if not isinstance(ext, DrivefxExtractor):
            raise TypeError(f"measure_signal needs a drivefx extractor, got {type(ext).__name__}")
        device = next(ext.parameters()).device
        x = torch.as_tensor(np.array(frames)).to(device).float() / 255.0
        policy.set_training_mode(False)
        with torch.no_grad():
            acting = ext(x)
        policy.set_training_mode(True)
        learning, ratios = _regression_gradients(ext, x)
        gated = _gated(policy, x, ratios)
        first_rollout, blind_updates = None, None
        if ext.norm == "train" and has_batchnorm(ext.backbone):
            first_rollout = acting
            acting, blind_updates = _acting_after_updates(policy, x)
        policy.set_training_mode(False)
    counted = {k: v for k, v in ratios.items() if k not in gated}
    if counted:
        worst = min(counted, key=lambda k: counted[k])
        first = next(iter(counted))
    else:  # nothing trainable: nothing to learn, nothing dead
        worst, first = "", ""
    a = acting.detach().float()
    return SignalReport(
        extractor=ext.spec_name, norm=ext.norm, frames=len(x), scenario=str(scenario),
        spread_acting=feature_spread(a), spread_learning=feature_spread(learning),
        max_difference_acting=float((a.max(0).values - a.min(0).values).max()),
        feature_scale=float(a.abs().mean()),
        min_gradient_ratio=ratios[worst] if worst else float("inf"),
        min_gradient_layer=worst, first_layer_gradient_ratio=ratios[first] if first else float("inf"),
        has_batchnorm=ext.had_batchnorm,
        layers=len(ratios), gated_layers=gated, gradient_ratios=ratios,
        blind_updates=blind_updates,
        spread_first_rollout=None if first_rollout is None else feature_spread(first_rollout),
        feature_scale_first_rollout=None if first_rollout is None else float(first_rollout.abs().mean()),
    )


def scenario_frames(scenario: str = "paper", env_options: Mapping[str, Any] | None = None,
                    n: int = CHECK_FRAMES, seed: int = 0) -> np.ndarray:
    """The frames the check feeds: ``n`` observations of ``scenario`` (cached per arguments)."""
    from drivefx_core.scenarios.frames import sample_frames

    return sample_frames(scenario, n, seed, **dict(env_options or {}))


def check_signal(
    extractor: str,
    extractor_kwargs: Mapping[str, Any] | None = None,
    *,
    scenario: str = "paper",
    env_options: Mapping[str, Any] | None = None,
    net_arch: Any = None,
    seed: int = 0,
    n: int = CHECK_FRAMES,
) -> SignalReport:
    """Measure ``extractor`` on ``n`` frames of ``scenario``; raise :class:`BlindExtractorError` if it fails.

    ``env_options``: ``make_env``'s (``stack_size``, ``config``), so the frames are
    what the network will see. The calibration of ``norm=calibrate`` uses other
    frames of the same scenario (another seed), as a trial's does.
    """
    frames = scenario_frames(scenario, env_options, n, seed)
    calib = scenario_frames(scenario, env_options, n, seed + 1)
    report = measure_signal(extractor, frames, extractor_kwargs, calibration_frames=calib,
                            scenario=scenario, net_arch=net_arch, seed=seed)
    if not report.passed():
        raise BlindExtractorError(report.message())
    return report


__all__ = [
    "CHECK_FRAMES",
    "MAX_BLIND_UPDATES",
    "UPDATE_FORWARDS",
    "MIN_FEATURE_SCALE",
    "MIN_GRADIENT_RATIO",
    "MIN_SPREAD",
    "BlindExtractorError",
    "SignalReport",
    "build_as_ppo",
    "check_signal",
    "feature_spread",
    "gradient_ratios",
    "measure_signal",
    "scenario_frames",
]
