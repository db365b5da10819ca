"""The SB3 features extractor every drivefx backbone runs inside.

``DrivefxExtractor`` is the one class SB3 sees (its import path is stable:
saved models cloudpickle it in ``policy_kwargs``). It builds
adapter -> backbone -> projection to ``features_dim`` from a registered name.

Plain SB3 code needs only :func:`policy_kwargs`::

    PPO("CnnPolicy", env, policy_kwargs=drivefx_core.policy_kwargs("resnet18", pretrained=True))
"""

from __future__ import annotations

import contextvars
import functools
import os
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from drivefx_core.adapters import InputAdapter
from drivefx_core.errors import ConfigError, ObservationSpaceError, did_you_mean
from drivefx_core.norm import NORM_MODES, batchnorm_to_groupnorm, keep_batchnorm_in_eval
from drivefx_core.registry import get_registry
from drivefx_core.spec import BuildContext, ExtractorSpec
from drivefx_core.speed import check_speed_options
from drivefx_core.weights import load_pretrained, locate_weights

MIN_IMAGE_SIZE = 64
MAX_CHANNELS = 16
DEFAULT_FEATURES_DIM = 256
# Identical policy and value heads for every extractor: SB3 would otherwise give
# NatureCNN linear heads ([]) and every other extractor [64, 64].
DEFAULT_NET_ARCH: dict[str, list[int]] = {"pi": [64, 64], "vf": [64, 64]}

# Options handled by core for every extractor; the rest go to the spec's factory.
# precision / channels_last / compile are the extractor's speed options (drivefx_core.speed);
# fused_adam is the optimizer's (drivefx_core.optim), taken by policy_kwargs.
CORE_OPTIONS = (
    "features_dim", "pretrained", "weights", "norm", "resize",
    "precision", "channels_last", "compile", "fused_adam",
)

class _FlattenKeepingLayout(torch.autograd.Function):
    """``x.flatten(1)`` of a channels_last map whose gradient comes back channels_last.

    Flattening NHWC storage in NCHW order copies; autograd's gradient of that copy
    is an NCHW tensor, and the backbone's last element-wise backward (e.g. the
    ReLU's ``threshold_backward``, saved output NHWC) then runs a slow mixed-layout
    kernel (nature_cnn: ~5x that op's time). Same values and gradients.
    """

    @staticmethod
    def forward(ctx: Any, x: torch.Tensor) -> torch.Tensor:
        ctx.shape = x.shape
        return x.flatten(1)

    @staticmethod
    def backward(ctx: Any, g: torch.Tensor) -> torch.Tensor:
        return g.reshape(ctx.shape).contiguous(memory_format=torch.channels_last)


class FeatureFlatten(nn.Module):
    """``nn.Flatten()`` for backbone outputs, layout-aware for channels_last maps."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if (x.dim() == 4 and x.requires_grad and not x.is_contiguous()
                and x.is_contiguous(memory_format=torch.channels_last)):
            return _FlattenKeepingLayout.apply(x)
        return x.flatten(1)


_loading_saved_model = contextvars.ContextVar("drivefx_loading_saved_model", default=False)


@contextmanager
def loading_saved_model() -> Iterator[None]:
    """Skip reading pretrained files while SB3 rebuilds a saved model.

    The saved parameters replace them right after, so a model trained with
    pretrained weights reloads on a machine that does not have the weights.
    """
    token = _loading_saved_model.set(True)
    try:
        yield
    finally:
        _loading_saved_model.reset(token)


def check_image_space(space: gym.Space, name: str = "extractor") -> tuple[int, int, int]:
    """``(C, H, W)`` of a uint8 channel-first image space, or an :class:`ObservationSpaceError`."""
    if not isinstance(space, gym.spaces.Box) or len(space.shape) != 3:
        raise ObservationSpaceError(
            f"{name} needs a 3-D image Box (C, H, W), got {space}; use an image observation "
            "(drivefx scenarios give Box(0, 255, (stack, 150, 150), uint8))."
        )
    if space.dtype != np.uint8 or np.any(space.low != 0) or np.any(space.high != 255):
        raise ObservationSpaceError(
            f"{name} needs a uint8 image space with bounds [0, 255], got dtype {space.dtype}; "
            "keep observations as uint8 images (SB3 scales them to [0, 1])."
        )
    c, h, w = space.shape
    if c > MAX_CHANNELS and w <= MAX_CHANNELS:
        raise ObservationSpaceError(
            f"{name} needs channel-first (C, H, W) images, got {space.shape}, which looks "
            "channel-last; wrap the env in VecTransposeImage or transpose the observation."
        )
    if c > MAX_CHANNELS:
        raise ObservationSpaceError(
            f"{name} accepts at most {MAX_CHANNELS} channels (a frame stack), got {c}."
        )
    if h < MIN_IMAGE_SIZE or w < MIN_IMAGE_SIZE:
        raise ObservationSpaceError(
            f"{name} needs images of at least {MIN_IMAGE_SIZE}x{MIN_IMAGE_SIZE}, got {h}x{w}; "
            "render larger observations."
        )
    return int(c), int(h), int(w)


def split_options(spec: ExtractorSpec, kwargs: Mapping[str, Any]) -> dict[str, Any]:
    """Validate ``kwargs`` against ``spec`` and return the factory's options."""
    factory_opts = {k: v for k, v in kwargs.items() if k not in CORE_OPTIONS}
    unknown = sorted(set(factory_opts) - set(spec.options))
    if unknown:
        accepted = ", ".join(list(CORE_OPTIONS) + sorted(spec.options)) or "none"
        hint = did_you_mean(unknown[0], list(CORE_OPTIONS) + list(spec.options))
        raise ConfigError(
            f"extractor {spec.name!r} has no option {unknown[0]!r}.{hint} Accepted options: {accepted}."
        )
    norm = kwargs.get("norm", "freeze")
    if norm not in NORM_MODES:
        raise ConfigError(
            f"norm={norm!r} is not a BatchNorm mode; use one of {', '.join(NORM_MODES)}."
        )
    check_speed_options(
        kwargs.get("precision", "fp32"), kwargs.get("channels_last", False), kwargs.get("compile", False)
    )
    fd = kwargs.get("features_dim", DEFAULT_FEATURES_DIM)
    if not isinstance(fd, int) or isinstance(fd, bool) or fd < 1:
        raise ConfigError(f"features_dim must be a positive integer, got {fd!r}.")
    if (kwargs.get("pretrained") or kwargs.get("weights")) and spec.pretrained is None:
        raise ConfigError(
            f"extractor {spec.name!r} has no pretrained weights; drop pretrained/weights."
        )
    return {**spec.options, **factory_opts}


def _is_sb3_reinit(fn: Any) -> bool:
    # ActorCriticPolicy._build does module.apply(partial(self.init_weights, gain=...))
    return isinstance(fn, functools.partial) and fn.func is BasePolicy.init_weights


class DrivefxExtractor(BaseFeaturesExtractor):
    """Adapter -> registered backbone -> projection to ``features_dim``.

    :param observation_space: a uint8 channel-first image Box (C, H, W), C <= 16, H, W >= 64.
    :param extractor: a registered extractor name (``drivefx list-extractors``).
    :param features_dim: size of the features handed to the policy and value heads.
    :param pretrained: load the spec's pretrained weights (never downloaded; see ``weights``).
    :param weights: explicit local weights file (safetensors or torch state dict); implies pretrained.
    :param norm: BatchNorm handling, ``freeze`` | ``train`` | ``group`` (see :mod:`drivefx_core.norm`).
    :param resize: resize frames to the backbone's native size first.
    :param precision: ``fp32`` (default) | ``bf16`` (autocast in the extractor, fp32 output) |
        ``auto`` (measured per backbone and machine, :func:`drivefx_core.speed.resolve_speed`).
    :param channels_last: ``False`` (default) | ``True`` (NHWC weights and input) | ``auto``.
    :param compile: run the forward through ``torch.compile`` (default ``False``).
    :param options: the backbone's own options (``drivefx describe NAME`` lists them).

    Pretrained parameters survive PPO's ``ortho_init``: SB3's re-initialisation
    is applied to the projection only, never to a pretrained backbone.

    The speed options are resolved at the first forward (``auto`` needs the
    device the input is on) and then readable as :attr:`speed_settings`. The
    output is float32 whatever the precision, so SB3's heads run in fp32.
    """

    def __init__(
        self,
        observation_space: gym.spaces.Box,
        extractor: str = "nature_cnn",
        features_dim: int = DEFAULT_FEATURES_DIM,
        pretrained: bool = False,
        weights: str | os.PathLike | None = None,
        norm: str = "freeze",
        resize: bool = False,
        precision: str = "fp32",
        channels_last: bool | str = False,
        compile: bool = False,
        **options: Any,
    ) -> None:
        spec = get_registry().get(extractor)
        c, h, w = check_image_space(observation_space, f"extractor {spec.name!r}")
        factory_opts = split_options(
            spec,
            dict(options, features_dim=features_dim, norm=norm, pretrained=pretrained, weights=weights,
                 precision=precision, channels_last=channels_last, compile=compile),
        )
        super().__init__(observation_space, features_dim)
        self.spec_name = spec.name
        self.norm = norm
        self.pretrained = bool(pretrained or weights)
        normalise = spec.pretrained.grey_stats if self.pretrained and spec.pretrained else None
        self.adapter = InputAdapter(spec.adapter, c, resize=resize, normalise=normalise)
        bh, bw = self.adapter.output_hw(h, w)
        ctx = BuildContext(self.adapter.out_channels, bh, bw, features_dim)
        self.backbone = spec.factory(ctx, **factory_opts)
        self.weights_file: str | None = None
        if self.pretrained and not _loading_saved_model.get():
            path = locate_weights(spec, weights)
            load_pretrained(self.backbone, spec, self.adapter.out_channels, path)
            self.weights_file = str(path)
        if norm == "group":
            batchnorm_to_groupnorm(self.backbone)
        self.flatten = FeatureFlatten()
        with torch.no_grad():
            was_training = self.backbone.training
            self.backbone.eval()  # BatchNorm must not see the sizing sample
            sample = torch.as_tensor(observation_space.sample()[None]).float() / 255.0
            n_flat = self.flatten(self.backbone(self.adapter(sample))).shape[1]
            self.backbone.train(was_training)
        if spec.owns_projection:
            if n_flat != features_dim:
                raise ConfigError(
                    f"extractor {spec.name!r} produced {n_flat} features, not features_dim="
                    f"{features_dim}; its factory must honour ctx.features_dim."
                )
            self.projection: nn.Module = nn.Identity()
        else:
            self.projection = nn.Sequential(nn.Linear(n_flat, features_dim), nn.ReLU())
        self.train(self.training)
        # speed options: resolved at the first forward (see _resolve_speed)
        self.obs_shape = (c, h, w)
        self.speed_request = {"precision": precision, "channels_last": channels_last, "compile": compile}
        self._speed_build_kwargs = dict(options, features_dim=features_dim, norm=norm, resize=resize)
        self._speed_settings: dict[str, Any] | None = None
        self._fast = precision != "fp32" or channels_last is not False or compile
        self._channels_last_applied = False
        self._compiled = None

    def _features(self, observations: torch.Tensor) -> torch.Tensor:
        return self.projection(self.flatten(self.backbone(self.adapter(observations))))

    def _features_bf16(self, observations: torch.Tensor) -> torch.Tensor:
        with torch.autocast(observations.device.type, dtype=torch.bfloat16):
            out = self._features(observations)
        return out.float()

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

    def runtime_info(self, device: Any = None) -> dict[str, Any]:
        """What the backbone's code chose at run time on ``device`` (default: the parameters').

        Merges the dicts returned by every backbone submodule that defines
        ``runtime_info(device)`` (for example sam_msnet: C++ kernels or torch
        ops); ``{}`` when none does. The trial records it in ``status.json``
        under ``speed.implementation``: choices like these change float
        rounding, not the function.
        """
        if device is None:
            device = next(self.parameters()).device
        info: dict[str, Any] = {}
        for module in self.backbone.modules():
            hook = getattr(module, "runtime_info", None)
            if callable(hook):
                info.update(hook(torch.device(device)))
        return info

    def resolve_speed(self, device: Any = None, *, fused_adam: bool = False) -> dict[str, Any]:
        """Resolve the speed options for ``device`` (default: where the parameters are).

        ``fused_adam``: whether the optimizer built around this extractor is fused
        (the extractor cannot know); it is recorded in the result and its label.
        """
        from drivefx_core.speed import resolve_speed

        if device is None:
            device = next(self.parameters()).device
        self._speed_settings = resolve_speed(
            self.spec_name, self.obs_shape, device=device,
            extractor_kwargs=self._speed_build_kwargs, fused_adam=bool(fused_adam),
            **self.speed_request,
        )
        self._compiled = None
        return self._speed_settings

    def _speed_forward(self, observations: torch.Tensor) -> torch.Tensor:
        s = self._speed_settings
        if s is None or s["device"] != observations.device.type:
            s = self.resolve_speed(observations.device)
        if s["channels_last"]:
            if not self._channels_last_applied:
                # after SB3's ortho_init (nn.init.orthogonal_ needs contiguous weights)
                self.backbone.to(memory_format=torch.channels_last)
                self._channels_last_applied = True
            if observations.dim() == 4:
                observations = observations.contiguous(memory_format=torch.channels_last)
        fn = self._features_bf16 if s["precision"] == "bf16" else self._features
        if s["compile"]:
            if self._compiled is None:
                self._compiled = torch.compile(fn)
            fn = self._compiled
        return fn(observations)

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        if self._fast:
            return self._speed_forward(observations)
        return self._features(observations)

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_compiled"] = None  # a compiled function does not pickle or deepcopy
        return state

    def train(self, mode: bool = True) -> DrivefxExtractor:
        super().train(mode)
        if self.norm == "freeze":
            keep_batchnorm_in_eval(self.backbone)
        return self

    def apply(self, fn):  # noqa: ANN001 - nn.Module signature
        if getattr(self, "_channels_last_applied", False):
            # init functions (orthogonal_) need contiguous weights; the next forward converts back
            self.backbone.to(memory_format=torch.contiguous_format)
            self._channels_last_applied = False
        if self.pretrained and _is_sb3_reinit(fn):
            # SB3's ortho_init would overwrite the pretrained backbone: re-init the rest only.
            self.projection.apply(fn)
            fn(self)
            return self
        return super().apply(fn)


def policy_kwargs(
    extractor: str,
    *,
    features_dim: int = DEFAULT_FEATURES_DIM,
    net_arch: Any = None,
    fused_adam: bool | str = False,
    obs_shape: Any = (1, 150, 150),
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
    from drivefx_core.optim import check_fused_adam, optimizer_kwargs, resolve_fused_adam

    spec = get_registry().get(extractor)
    check_fused_adam(fused_adam)
    split_options(spec, dict(extractor_kwargs, features_dim=features_dim))
    out = {
        "features_extractor_class": DrivefxExtractor,
        "features_extractor_kwargs": dict(
            extractor=spec.name, features_dim=features_dim, **extractor_kwargs
        ),
        "net_arch": dict(DEFAULT_NET_ARCH) if net_arch is None else net_arch,
    }
    if fused_adam == "auto":
        from drivefx_core.speed import SPEED_DEFAULTS

        measure_kw = {k: v for k, v in extractor_kwargs.items() if k not in SPEED_DEFAULTS}
        fused_adam, _ = resolve_fused_adam(
            "auto", spec.name, obs_shape, device,
            dict(measure_kw, features_dim=features_dim),
        )
    opt = optimizer_kwargs(bool(fused_adam))
    if opt is not None:
        out["optimizer_kwargs"] = opt
    return out


def build_extractor(
    extractor: str,
    observation_space: gym.spaces.Box | None = None,
    **kwargs: Any,
) -> DrivefxExtractor:
    """Build a :class:`DrivefxExtractor` outside SB3 (default space: the paper's (1, 150, 150))."""
    if observation_space is None:
        observation_space = gym.spaces.Box(0, 255, (1, 150, 150), np.uint8)
    return DrivefxExtractor(observation_space, extractor=extractor, **kwargs)
