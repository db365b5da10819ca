"""The SB3 features extractor every drivefx backbone runs inside.

``DrivefxExtractor`` is the one class SB3 sees (its import path is stable:
saved models cloudpickle it in ``policy_kwargs``). It is the model layer's
:class:`~drivefx_core.model.extractor.ConcreteExtractor` (adapter -> backbone ->
projection to ``features_dim``) plus the decision of ``"auto"`` speed options
at the first forward, by the runtime layer (:mod:`drivefx_core.speed`).

Plain SB3 code needs only :func:`policy_kwargs`::

    PPO("CnnPolicy", env, policy_kwargs=drivefx_core.policy_kwargs("resnet18", pretrained=True))
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym

import drivefx_core.speed as speed
from drivefx_core.errors import ConfigError
from drivefx_core.model.extractor import (
    MAX_CHANNELS,
    MIN_IMAGE_SIZE,
    ConcreteExtractor,
    FeatureFlatten,
    check_image_space,
    image_space,
    loading_saved_model,
    split_options,
)
from drivefx_core.optim import optimizer_kwargs
from drivefx_core.options import (
    CORE_OPTIONS,
    DEFAULT_FEATURES_DIM,
    DEFAULT_HEAD,
    PAPER_OBS_SHAPE,
    SPEED_DEFAULTS,
    check_fused_adam,
    default,
    resolve_norm,
)
from drivefx_core.registry import get_registry

#: Identical policy and value heads for every extractor: SB3 would otherwise give
#: NatureCNN linear heads ([]) and every other extractor [64, 64].
DEFAULT_NET_ARCH: dict[str, list[int]] = {"pi": list(DEFAULT_HEAD), "vf": list(DEFAULT_HEAD)}


class DrivefxExtractor(ConcreteExtractor):
    """Adapter -> registered backbone -> projection to ``features_dim``: the class SB3 builds.

    The parameters are :class:`~drivefx_core.model.extractor.ConcreteExtractor`'s
    (``extractor``, ``features_dim``, ``pretrained``, ``weights``, ``norm``, ``resize``,
    ``precision``, ``channels_last``, ``compile`` and the backbone's own options).
    Here ``precision`` and ``channels_last`` may also be ``auto``: measured per backbone
    and machine (:func:`drivefx_core.speed.resolve_speed`) at the first forward, since
    ``auto`` needs the device the input is on; the result is readable as
    :attr:`speed_settings`. The output is float32 whatever the precision, so SB3's
    heads run in fp32.
    """

    @property
    def speed_settings(self) -> dict[str, Any] | None:
        """The resolved speed settings (:func:`drivefx_core.speed.resolve_speed`'s dict).

        ``None`` while an ``auto`` option waits for the first forward (it is
        measured on the input's device); call :meth:`resolve_speed` to force it.
        """
        if self._speed_settings is None and "auto" not in (
            self.speed_request["precision"], self.speed_request["channels_last"]
        ):
            return self.resolve_speed()
        return self._speed_settings

    def forward(self, observations: Any) -> Any:
        if self._needs_calibration and self.needs_calibration:
            raise ConfigError(
                f"extractor {self.spec_name!r} has norm='calibrate' but its BatchNorm statistics "
                "were never estimated (it would see every frame alike); call "
                "drivefx_core.calibrate_norm(model) after building the model, or pass another norm."
            )
        return super().forward(observations)

    def resolve_speed(self, device: Any = None, *, fused_adam: bool = False) -> dict[str, Any]:
        """Resolve the speed options for ``device`` (default: where the parameters are).

        ``fused_adam``: whether the optimizer built around this extractor is fused
        (the extractor cannot know); it is recorded in the result and its label.
        """
        if device is None:
            device = next(self.parameters()).device
        self._speed_settings = speed.resolve_speed(
            self.spec_name, self.obs_shape, device=device,
            extractor_kwargs=self._speed_build_kwargs, fused_adam=bool(fused_adam),
            **self.speed_request,
        )
        self._compiled = None
        return self._speed_settings


def policy_kwargs(
    extractor: str,
    *,
    features_dim: int = DEFAULT_FEATURES_DIM,
    net_arch: Any = None,
    fused_adam: bool | str = False,
    obs_shape: Any = PAPER_OBS_SHAPE,
    device: Any = "auto",
    **extractor_kwargs: Any,
) -> dict[str, Any]:
    """``policy_kwargs`` for SB3 (PPO, A2C...) that plug in a drivefx extractor.

    Validates the name and the options now, so mistakes surface before any
    environment or model is built. Policy and value heads are pinned to
    ``net_arch`` (default ``dict(pi=[64, 64], vf=[64, 64])``) for every extractor.
    ``fused_adam`` (False: SB3's Adam; True; "auto": measured, see
    :mod:`drivefx_core.optim`) sets the optimizer; ``obs_shape`` and ``device``
    (PPO's) are only used to measure "auto".
    """
    spec = get_registry().get(extractor)
    check_fused_adam(fused_adam)
    split_options(spec, dict(extractor_kwargs, features_dim=features_dim))
    # norm written out: a saved model reloads with the mode it trained with, whatever the
    # default is then (models saved without it reload as the default of their time, freeze)
    extractor_kwargs["norm"] = resolve_norm(extractor_kwargs.get("norm", default("norm")),
                                            bool(extractor_kwargs.get("pretrained") or extractor_kwargs.get("weights")))
    out = {
        "features_extractor_class": DrivefxExtractor,
        "features_extractor_kwargs": dict(
            extractor=spec.name, features_dim=features_dim, **extractor_kwargs
        ),
        "net_arch": dict(DEFAULT_NET_ARCH) if net_arch is None else net_arch,
    }
    if fused_adam == "auto":
        measure_kw = {k: v for k, v in extractor_kwargs.items() if k not in SPEED_DEFAULTS}
        fused_adam, _ = speed.resolve_fused_adam(
            "auto", spec.name, obs_shape, device,
            dict(measure_kw, features_dim=features_dim),
        )
    opt = optimizer_kwargs(bool(fused_adam))
    if opt is not None:
        out["optimizer_kwargs"] = opt
    return out


#: Frames :func:`calibrate_norm` estimates BatchNorm statistics from, by default.
CALIBRATION_FRAMES: int = 256


def calibrate_norm(
    model: Any,
    frames: Any = None,
    *,
    scenario: str = "paper",
    seed: int = 0,
    n: int = CALIBRATION_FRAMES,
    **env_options: Any,
) -> int:
    """Estimate the BatchNorm statistics of a ``norm="calibrate"`` extractor, then freeze them.

    ``model``: an SB3 algorithm (``PPO``), its policy, or a :class:`DrivefxExtractor`;
    call it once, right after building the model (SB3's ``ortho_init`` re-initialises
    the weights the statistics describe). ``frames``: uint8 observations ``(N, C, H, W)``;
    default ``n`` frames of ``scenario`` with ``env_options`` (``stack_size``,
    ``config``: the env the model trains on) under small random steering
    (:func:`drivefx_core.scenarios.frames.sample_frames`, env seeds apart from
    training and evaluation). Returns the number of BatchNorm layers calibrated (0 for
    a backbone without BatchNorm, a pretrained one, or another ``norm``).
    """
    extractors = _drivefx_extractors(model)
    if not any(e.needs_calibration for e in extractors):
        return 0
    if frames is None:
        from drivefx_core.scenarios.frames import sample_frames

        frames = sample_frames(scenario, n, seed, **env_options)
    return sum(e.calibrate_norm(frames) for e in extractors)


def _drivefx_extractors(model: Any) -> list[DrivefxExtractor]:
    policy = getattr(model, "policy", model)
    if isinstance(policy, DrivefxExtractor):
        return [policy]
    found = {id(m): m for m in policy.modules() if isinstance(m, DrivefxExtractor)}
    return list(found.values())


def build_extractor(
    extractor: str,
    observation_space: gym.spaces.Box | None = None,
    **kwargs: Any,
) -> DrivefxExtractor:
    """Build a :class:`DrivefxExtractor` outside SB3 (default space: the paper's (1, 150, 150))."""
    if observation_space is None:
        observation_space = image_space(PAPER_OBS_SHAPE)
    return DrivefxExtractor(observation_space, extractor=extractor, **kwargs)


__all__ = [
    "CORE_OPTIONS",
    "DEFAULT_FEATURES_DIM",
    "DEFAULT_NET_ARCH",
    "MAX_CHANNELS",
    "MIN_IMAGE_SIZE",
    "DrivefxExtractor",
    "FeatureFlatten",
    "build_extractor",
    "calibrate_norm",
    "check_image_space",
    "loading_saved_model",
    "policy_kwargs",
    "split_options",
]
