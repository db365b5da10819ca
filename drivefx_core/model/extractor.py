"""The extractor network with concrete settings: adapter -> registered backbone -> projection.

:class:`ConcreteExtractor` builds and runs one registered backbone with the speed
settings it is given. It never measures: an ``"auto"`` speed option is decided
above it (:class:`drivefx_core.extractor.DrivefxExtractor` at its first forward,
or a study once per arm when it plans, :mod:`drivefx_core.speed`).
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

from drivefx_core.errors import ConfigError, ObservationSpaceError, did_you_mean
from drivefx_core.model.adapters import InputAdapter
from drivefx_core.model.norm import (
    LEGACY_NORM,
    batchnorm_to_groupnorm,
    calibrate_batchnorm,
    has_batchnorm,
    keep_batchnorm_in_eval,
)
from drivefx_core.model.weights import load_pretrained, locate_weights
from drivefx_core.options import (
    CORE_OPTIONS,
    DEFAULT_FEATURES_DIM,
    PAPER_OBS_SHAPE,
    check_option,
    check_speed_options,
    default,
    resolve_norm,
)
from drivefx_core.registry import get_registry
from drivefx_core.spec import BuildContext, ExtractorSpec

MIN_IMAGE_SIZE = 64
MAX_CHANNELS = 16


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
    check_option("norm", kwargs.get("norm", default("norm")))
    check_speed_options(*(kwargs.get(k, default(k)) for k in ("precision", "channels_last", "compile")))
    check_option("features_dim", kwargs.get("features_dim", DEFAULT_FEATURES_DIM))
    if (kwargs.get("pretrained") or kwargs.get("weights")) and spec.pretrained is None:
        raise ConfigError(
            f"extractor {spec.name!r} has no pretrained weights; drop pretrained/weights."
        )
    return {**spec.options, **factory_opts}


def _is_sb3_reinit(fn: Any) -> bool:
    # ActorCriticPolicy._build does module.apply(partial(self.init_weights, gain=...))
    return isinstance(fn, functools.partial) and fn.func is BasePolicy.init_weights


class ConcreteExtractor(BaseFeaturesExtractor):
    """Adapter -> registered backbone -> projection to ``features_dim``, concrete settings.

    :param observation_space: a uint8 channel-first image Box (C, H, W), C <= 16, H, W >= 64.
    :param extractor: a registered extractor name (``drivefx list-extractors``).
    :param features_dim: size of the features handed to the policy and value heads.
    :param pretrained: load the spec's pretrained weights (never downloaded; see ``weights``).
    :param weights: explicit local weights file (safetensors or torch state dict); implies pretrained.
    :param norm: BatchNorm handling, ``auto`` (``group`` from scratch, ``freeze`` pretrained) |
        ``group`` | ``calibrate`` | ``freeze`` | ``train`` (see :mod:`drivefx_core.model.norm`);
        a saved model that recorded none reloads with the default it was trained with
        (``freeze``). :attr:`norm` is the concrete mode.
    :param resize: resize frames to the backbone's native size first.
    :param precision: ``fp32`` (default) | ``bf16`` (autocast in the extractor, fp32 output).
    :param channels_last: ``False`` (default) | ``True`` (NHWC weights and input).
    :param compile: run the forward through ``torch.compile`` (default ``False``).
    :param options: the backbone's own options (``drivefx describe NAME`` lists them).

    Pretrained parameters survive PPO's ``ortho_init``: SB3's re-initialisation
    is applied to the projection only, never to a pretrained backbone.

    The output is float32 whatever the precision, so SB3's heads run in fp32.
    This class runs concrete speed settings only: ``"auto"`` is accepted as a
    request and decided by a subclass's :meth:`resolve_speed`
    (:class:`drivefx_core.extractor.DrivefxExtractor`, the class SB3 sees).
    """

    def __init__(
        self,
        observation_space: gym.spaces.Box,
        extractor: str = "nature_cnn",
        features_dim: int = DEFAULT_FEATURES_DIM,
        pretrained: bool = False,
        weights: str | os.PathLike | None = None,
        norm: str = default("norm"),
        resize: bool = default("resize"),
        precision: str = default("precision"),
        channels_last: bool | str = default("channels_last"),
        compile: bool = default("compile"),
        **options: Any,
    ) -> None:
        spec = get_registry().get(extractor)
        if norm in (None, "auto") and _loading_saved_model.get():
            # saved models record their concrete mode; one that recorded none was saved
            # before drivefx wrote it, and ran the default of its time
            norm = LEGACY_NORM
        norm = resolve_norm(norm, bool(pretrained or weights))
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
        #: the backbone as built had BatchNorm layers (before ``norm=group`` replaced them)
        self.had_batchnorm = has_batchnorm(self.backbone)
        if norm == "group":
            batchnorm_to_groupnorm(self.backbone)
        # norm=calibrate: statistics from real frames after SB3's initialisation
        # (calibrate_norm); pretrained backbones keep ImageNet's, so need none
        self._needs_calibration = (norm == "calibrate" and not self.pretrained
                                   and has_batchnorm(self.backbone))
        if self._needs_calibration:
            # saved with the model: a checkpoint or model.zip reloads calibrated
            self.register_buffer("norm_calibrated", torch.zeros((), dtype=torch.uint8))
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

    @property
    def precision(self) -> str:
        """The precision the forward runs in (``"fp32"``, ``"bf16"``...).

        The resolved setting once the first forward (or :meth:`resolve_speed`) has
        decided it; before that the request, which may still be ``"auto"``.
        """
        settings = self._speed_settings or self.speed_request
        return str(settings.get("precision", self.speed_request["precision"]))

    def _features(self, observations: torch.Tensor) -> torch.Tensor:
        return self.projection(self.flatten(self.backbone(self.adapter(observations))))

    def _features_bf16(self, observations: torch.Tensor) -> torch.Tensor:
        with torch.autocast(observations.device.type, dtype=torch.bfloat16):
            out = self._features(observations)
        return out.float()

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
        """The concrete speed settings on ``device`` (default: where the parameters are).

        Here they are the request itself; ``"auto"`` is refused (a subclass decides it).
        """
        if "auto" in (self.speed_request["precision"], self.speed_request["channels_last"]):
            raise ConfigError(
                f"extractor {self.spec_name!r}: 'auto' speed options are decided by "
                "drivefx_core.extractor.DrivefxExtractor; pass concrete values here."
            )
        if device is None:
            device = next(self.parameters()).device
        self._speed_settings = {**self.speed_request, "device": torch.device(device).type,
                                "fused_adam": bool(fused_adam)}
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

    def train(self, mode: bool = True) -> ConcreteExtractor:
        super().train(mode)
        if self.norm in ("freeze", "calibrate"):
            keep_batchnorm_in_eval(self.backbone)
        return self

    @property
    def needs_calibration(self) -> bool:
        """``norm="calibrate"`` with BatchNorm statistics not estimated yet (:meth:`calibrate_norm`)."""
        return self._needs_calibration and not bool(self.norm_calibrated)

    def calibrate_norm(self, frames: Any, batch_size: int = 64) -> int:
        """Estimate the backbone's BatchNorm statistics from ``frames`` (``norm="calibrate"``).

        ``frames``: uint8 observations ``(N, C, H, W)`` as the env gives them (e.g.
        :func:`drivefx_core.scenarios.frames.sample_frames`). Call it after SB3 built
        the policy (its ``ortho_init`` re-initialises the weights the statistics are
        of). A no-op returning 0 unless :attr:`needs_calibration`; else the number
        of BatchNorm layers calibrated. The statistics are then frozen.
        """
        if not self.needs_calibration:
            return 0
        device = next(self.parameters()).device
        x = torch.tensor(np.asarray(frames))  # a copy: sampled frames are read-only
        if x.dim() != 4 or tuple(x.shape[1:]) != tuple(self.obs_shape):
            raise ConfigError(
                f"extractor {self.spec_name!r}: calibration frames must be (N, *{tuple(self.obs_shape)}), "
                f"got {tuple(x.shape)}; pass observations of the env the model trains on."
            )
        with torch.no_grad():
            batches = [self.adapter(x[i:i + batch_size].to(device).float() / 255.0)
                       for i in range(0, len(x), batch_size)]
        n = calibrate_batchnorm(self.backbone, batches)
        self.norm_calibrated.fill_(1)
        self.train(self.training)  # frozen again
        return n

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


def image_space(obs_shape: Any = PAPER_OBS_SHAPE) -> gym.spaces.Box:
    """The uint8 image Box of ``obs_shape`` (default: the paper's (1, 150, 150))."""
    return gym.spaces.Box(0, 255, tuple(int(s) for s in obs_shape), np.uint8)


def build_concrete(extractor: str, obs_shape: Any = PAPER_OBS_SHAPE, **kwargs: Any) -> ConcreteExtractor:
    """A :class:`ConcreteExtractor` for ``obs_shape`` without pretrained files (what calibration times)."""
    kw = {k: v for k, v in kwargs.items() if k not in ("pretrained", "weights")}
    return ConcreteExtractor(image_space(obs_shape), extractor=extractor, **kw)

