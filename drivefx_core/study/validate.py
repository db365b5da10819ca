"""Extractor validation: everything about one extractor that can fail, checked before training."""

from __future__ import annotations

import contextlib
from collections.abc import Mapping, Sequence
from typing import Any

from drivefx_core.config import Config
from drivefx_core.errors import (
    ConfigError,
    DrivefxError,
    did_you_mean,
    first_line,
)
from drivefx_core.evaluation import env_options
from drivefx_core.extractor import (
    CORE_OPTIONS,
    DrivefxExtractor,
    loading_saved_model,
    policy_kwargs,
)
from drivefx_core.model.norm import has_batchnorm
from drivefx_core.model.weights import locate_weights
from drivefx_core.options import default, resolve_norm
from drivefx_core.registry import get_registry


def _check_option_names(name: str, kwargs: Mapping[str, Any]) -> None:
    spec = get_registry().get(name)
    accepted = list(CORE_OPTIONS) + sorted(spec.options)
    for key in kwargs:
        if key not in accepted:
            raise ConfigError(
                f"extractor {name!r} has no option {key!r}.{did_you_mean(key, accepted)} "
                f"Its options: {', '.join(accepted)}. Set an option for one extractor only with "
                f"extractors.{name}.<option>=VALUE."
            )


def validate_extractor(name: str, kwargs: Mapping[str, Any], config: Config, obs_space: Any) -> bool:
    """Everything about one extractor that can fail, checked without training.

    The registry name, option names (``policy_kwargs``), pretrained weights on disk,
    and one real build on the scenario's observation space (factories check values).
    Returns whether the built backbone has BatchNorm (its ``norm`` then matters).
    """
    spec = get_registry().get(name)
    _check_option_names(spec.name, kwargs)
    checked = dict(kwargs)
    if checked.get("fused_adam") == "auto":  # a valid value; measured once at planning, not here
        checked["fused_adam"] = False
    policy_kwargs(spec.name, net_arch=config.net_arch(), **checked)
    if kwargs.get("pretrained") or kwargs.get("weights"):
        locate_weights(spec, kwargs.get("weights"))
    try:
        import torch

        # with pretrained weights, load them for real: a corrupt file or one of another
        # architecture is found here, not when each trial starts
        weights = bool(kwargs.get("pretrained") or kwargs.get("weights"))
        check_model_memory(spec.name, checked, obs_space)  # features_dim=10**9: not built for real
        with torch.no_grad(), contextlib.nullcontext() if weights else loading_saved_model():
            built = DrivefxExtractor(obs_space, extractor=spec.name, **dict(kwargs))
        return has_batchnorm(built.backbone) or built.norm == "group"
    except DrivefxError:
        raise
    except Exception as exc:
        first = first_line(exc)
        raise ConfigError(
            f"extractor {name!r} cannot be built with options {dict(kwargs)}: "
            f"{type(exc).__name__}: {first}"
        ) from None


def with_norm(kwargs: Mapping[str, Any], batchnorm: bool) -> dict[str, Any]:
    """``kwargs`` with the BatchNorm mode written in when it matters (a BatchNorm backbone).

    Recorded in the trial's settings, so the fingerprint of a BatchNorm arm names
    the mode it trains with, and a change of drivefx's default is a change of
    settings, never a silent one; arms without BatchNorm keep their fingerprints.
    """
    out = dict(kwargs)
    if batchnorm:  # "auto" (the default) made concrete, once, like the speed options
        out["norm"] = resolve_norm(out.get("norm", default("norm")),
                                   bool(out.get("pretrained") or out.get("weights")))
    return out


def check_arm_signal(
    name: str, label: str, kwargs: Mapping[str, Any], config: Config,
    allow_blind: Sequence[str] = (),
) -> dict[str, Any]:
    """The signal check of one arm on its scenario's frames, before any training.

    Builds the arm as PPO will (seed ``study.first_seed``), on frames of the study's
    scenario and observation settings, and refuses it in one line if it is blind or
    dead (:mod:`drivefx_core.signalcheck`), unless ``allow_blind`` names it (or holds
    ``all``). Returns the measured values (``study.json`` records them per arm).
    """
    from drivefx_core.signalcheck import BlindExtractorError, measure_signal, scenario_frames

    opts = env_options(config.env.stack_size, config.env.config)
    seed = int(config.study.first_seed)
    frames = scenario_frames(config.env.scenario, opts, seed=seed)
    calib = scenario_frames(config.env.scenario, opts, seed=seed + 1)
    try:
        report = measure_signal(name, frames, kwargs, calibration_frames=calib,
                                scenario=config.env.scenario, net_arch=config.net_arch(), seed=seed)
    except Exception as exc:  # noqa: BLE001 - the plugin's forward raised: its trial reports it
        # not a blind network but a broken one: each trial fails with the error and its
        # traceback (error.txt), while the other arms run, as for any plugin that raises
        return {"error": f"{type(exc).__name__}: {first_line(exc)}", "passed": None}
    allowed = {a for a in allow_blind}
    if not report.passed() and not allowed & {name, label, "all"}:
        raise BlindExtractorError(
            f"{report.message()} Nothing was trained; to train it anyway, add --allow-blind {name}."
        )
    return report.to_dict()


def check_model_memory(name: str, kwargs: Mapping[str, Any], obs_space: Any) -> None:
    """Refuse an extractor whose parameters this machine cannot hold (counted on the meta
    device: nothing allocated). A factory that cannot build on the meta device is not checked."""
    import torch

    from drivefx_core.extractor import DrivefxExtractor, loading_saved_model
    from drivefx_core.introspect import count_parameters
    from drivefx_core.memory import check_fits, parameter_bytes

    try:
        with torch.device("meta"), loading_saved_model():
            n = count_parameters(DrivefxExtractor(obs_space, extractor=name, **dict(kwargs)))[0]
    except Exception:
        return
    opts = ", ".join(f"{k}={v}" for k, v in kwargs.items() if isinstance(v, int) and not isinstance(v, bool))
    check_fits(f"extractor {name!r}" + (f" with {opts}" if opts else "") + f" ({n:,} parameters)",
               parameter_bytes(n), "lower extractor.features_dim (or the option that sizes the network)")


def check_memory(config: Config, obs_space: Any, trials: int = 1) -> None:
    """Refuse, in one line, a trial (or ``study.jobs`` trials at once) this machine cannot hold."""
    from drivefx_core.executors.pool import resolve_jobs
    from drivefx_core.memory import check_trial_fits

    jobs = config.study.jobs
    at_once = min(max(1, int(trials)), resolve_jobs("auto" if jobs == 0 else jobs, config.train.n_envs))
    check_trial_fits(tuple(obs_space.shape), n_envs=config.train.n_envs, n_steps=config.ppo.n_steps,
                     batch_size=config.ppo.batch_size, jobs=at_once,
                     itemsize=getattr(getattr(obs_space, "dtype", None), "itemsize", 1))
