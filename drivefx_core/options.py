"""The core options: the one table of what every extractor accepts besides its own options.

Each :class:`CoreOption` has a name, a default, a validator and the line of
documentation that docs/configuration.md shows (a test checks the two agree).
The extractor (``DrivefxExtractor``, ``policy_kwargs``), the config
(``[extractor]``), the speed code and the report all read :data:`CORE_OPTIONS`;
none of them writes a default of its own.

Also here: the shapes every part of drivefx shares (the paper's observation and
the policy/value heads), so no module repeats them.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from drivefx_core.errors import ConfigError
from drivefx_core.numbers import check_positive_int

#: The paper's observation: one 150x150 grey frame, channel-first.
PAPER_OBS_SHAPE: tuple[int, int, int] = (1, 150, 150)
#: Policy and value MLP sizes after the features, identical for every extractor
#: (SB3 would give NatureCNN linear heads ([]) and every other extractor [64, 64]).
DEFAULT_HEAD: tuple[int, ...] = (64, 64)

NORM_MODES: tuple[str, ...] = ("auto", "group", "calibrate", "freeze", "train")
PRECISIONS: tuple[str, ...] = ("fp32", "bf16", "auto")
CHANNELS_LAST_VALUES: tuple[Any, ...] = (False, True, "auto")
FUSED_ADAM_VALUES: tuple[Any, ...] = (False, True, "auto")


def _features_dim(value: Any) -> None:
    check_positive_int(value, "features_dim")


def _norm(value: Any) -> None:
    if value not in NORM_MODES:
        raise ConfigError(
            f"norm={value!r} is not a BatchNorm mode; use one of {', '.join(NORM_MODES)}."
        )


def _precision(value: Any) -> None:
    if value not in PRECISIONS:
        raise ConfigError(
            f"precision={value!r} is not valid; use one of {', '.join(map(repr, PRECISIONS))} "
            "(fp32 is SB3's default; auto measures which is faster)."
        )


def _channels_last(value: Any) -> None:
    if not (value in CHANNELS_LAST_VALUES and (isinstance(value, bool) or value == "auto")):
        raise ConfigError(f"channels_last={value!r} is not valid; use False, True or 'auto'.")


def _compile(value: Any) -> None:
    if not isinstance(value, bool):
        raise ConfigError(f"compile={value!r} is not valid; use False or True.")


def _fused_adam(value: Any) -> None:
    if not (isinstance(value, bool) or value == "auto"):
        raise ConfigError(
            f"fused_adam={value!r} is not valid: use false (SB3's Adam), true (torch's fused "
            f"Adam) or 'auto' (measured on this machine)."
        )


@dataclass(frozen=True)
class CoreOption:
    """One core option.

    :param name: the keyword (``policy_kwargs(name, features_dim=...)``, ``extractor.features_dim``).
    :param default: the value when not given.
    :param doc: the meaning, as docs/configuration.md states it.
    :param validate: raises a one-line ``ConfigError`` for a value that is not valid (or None).
    :param kind: ``build`` (the extractor's construction), ``speed`` (the extractor's speed
        options: same function, other speed or rounding) or ``optimizer`` (taken by
        ``policy_kwargs``, not an extractor keyword).
    :param config_field: a typed field of ``[extractor]`` (the others travel as options).
    :param auto: accepts ``"auto"`` (decided once per arm when a study is planned).
    """

    name: str
    default: Any
    doc: str
    validate: Callable[[Any], None] | None = None
    kind: str = "build"
    config_field: bool = False
    auto: bool = False


CORE_OPTION_TABLE: tuple[CoreOption, ...] = (
    CoreOption("features_dim", 256, "size of the features given to the policy and value heads",
               _features_dim, config_field=True),
    CoreOption("pretrained", False, "load pretrained weights (refused for extractors without; "
               "prefer `--pretrained`)", config_field=True),
    CoreOption("weights", None, "explicit local weights file (implies pretrained)", config_field=True),
    CoreOption("norm", "auto", "BatchNorm handling: `auto` (`group` from scratch, `freeze` with "
               "pretrained weights; decided per arm at planning and recorded), `group`, `calibrate` "
               "(statistics from the scenario's frames at initialisation, then frozen), `freeze` or "
               "`train` (docs/extractors.md, \"BatchNorm from scratch\")", _norm, config_field=True),
    CoreOption("resize", False, "resize frames to the backbone's native size first", config_field=True),
    CoreOption("precision", "fp32", "speed option: `fp32`, `bf16` (autocast in the extractor) or "
               "`auto` (measured per backbone); changes numerics", _precision, "speed", auto=True),
    CoreOption("channels_last", False, "speed option: NHWC weights and input, `true`/`false`/`auto`",
               _channels_last, "speed", auto=True),
    CoreOption("compile", False, "speed option: `torch.compile` the extractor's forward", _compile,
               "speed"),
    CoreOption("fused_adam", False, "speed option: torch's fused Adam instead of SB3's "
               "(`true`/`false`/`auto`); changes rounding", _fused_adam, "optimizer", auto=True),
)

#: name -> :class:`CoreOption`
OPTIONS: dict[str, CoreOption] = {o.name: o for o in CORE_OPTION_TABLE}
#: Options handled by core for every extractor; the rest go to the spec's factory.
CORE_OPTIONS: tuple[str, ...] = tuple(OPTIONS)
#: The typed keys of ``[extractor]`` (config.ExtractorConfig's fields besides ``options``).
CONFIG_OPTIONS: tuple[str, ...] = tuple(o.name for o in CORE_OPTION_TABLE if o.config_field)
#: The extractor's speed options with their defaults (the baseline: SB3's fp32, NCHW, eager).
SPEED_DEFAULTS: dict[str, Any] = {o.name: o.default for o in CORE_OPTION_TABLE if o.kind == "speed"}
#: The speed options that accept "auto".
AUTO_OPTIONS: tuple[str, ...] = tuple(o.name for o in CORE_OPTION_TABLE if o.auto)
#: Options that are not backbone construction options (what a calibration builds without).
NOT_BUILD_OPTIONS: frozenset[str] = frozenset(
    {"pretrained", "weights"} | {o.name for o in CORE_OPTION_TABLE if o.kind != "build"}
)
DEFAULT_FEATURES_DIM: int = OPTIONS["features_dim"].default


def default(name: str) -> Any:
    """The default of core option ``name``."""
    return OPTIONS[name].default


def resolve_norm(norm: Any, pretrained: bool = False) -> str:
    """The concrete BatchNorm mode of ``norm``: ``auto`` is ``freeze`` with pretrained weights
    (their ImageNet statistics) and ``group`` from scratch (docs/extractors.md, "BatchNorm
    from scratch": the mode the ablation chose); any other mode is itself."""
    if norm is None or norm == "auto":
        return "freeze" if pretrained else "group"
    return str(norm)


def check_option(name: str, value: Any) -> None:
    """Validate one core option value (one-line ``ConfigError``)."""
    check = OPTIONS[name].validate
    if check is not None:
        check(value)


def check_speed_options(precision: Any = "fp32", channels_last: Any = False, compile: Any = False) -> None:
    """Raise a one-line :class:`ConfigError` for a speed option value that is not valid."""
    check_option("precision", precision)
    check_option("channels_last", channels_last)
    check_option("compile", compile)


def check_fused_adam(value: Any) -> None:
    """``ConfigError`` unless ``value`` is False, True or "auto"."""
    check_option("fused_adam", value)


def option_values(kwargs: Mapping[str, Any], names: tuple[str, ...]) -> dict[str, Any]:
    """``{name: kwargs.get(name, default)}`` for the core options ``names``."""
    return {n: kwargs.get(n, OPTIONS[n].default) for n in names}


__all__ = [
    "AUTO_OPTIONS",
    "CONFIG_OPTIONS",
    "CORE_OPTIONS",
    "CORE_OPTION_TABLE",
    "DEFAULT_FEATURES_DIM",
    "DEFAULT_HEAD",
    "NORM_MODES",
    "OPTIONS",
    "PAPER_OBS_SHAPE",
    "SPEED_DEFAULTS",
    "CoreOption",
    "check_fused_adam",
    "check_option",
    "check_speed_options",
    "default",
    "resolve_norm",
]
