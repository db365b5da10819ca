"""Making one scenario env: :func:`make_env` and the options it accepts."""

from __future__ import annotations

from typing import Any

from drivefx_core.errors import ConfigError, did_you_mean
from drivefx_core.scenarios.registry import DEFAULT_SCENARIO, get_scenario
from drivefx_core.scenarios.rendering import ensure_headless_video_driver

#: Keyword options :func:`make_env` accepts.
MAKE_ENV_OPTIONS: tuple[str, ...] = ("stack_size", "config", "render_mode")

def check_options(options: dict[str, Any]) -> None:
    """Raise ``ConfigError`` for an option :func:`make_env` does not know."""
    for key in options:
        if key not in MAKE_ENV_OPTIONS:
            raise ConfigError(
                f"Option {key!r} is not a scenario option: make_env accepts "
                f"{', '.join(MAKE_ENV_OPTIONS)}; highway-env settings go in config={{...}}."
                f"{did_you_mean(key, MAKE_ENV_OPTIONS)}"
            )
    render_mode = options.get("render_mode")
    if render_mode not in (None, "rgb_array", "human"):
        raise ConfigError(
            f"render_mode={render_mode!r} is not supported: use None, 'rgb_array' or 'human'."
        )


def make_env(name: str = DEFAULT_SCENARIO, seed: int | None = None, **options: Any):
    """Make scenario ``name`` (a name or a ``drivefx/...`` env id) as a gymnasium env.

    ``seed`` seeds the first ``reset()`` called without a seed (later resets
    continue the env's RNG), so the same seed gives the same episodes.
    Options: ``stack_size`` (frames per observation, default 1), ``config`` (a
    dict merged into the scenario's highway-env config; ``observation`` and
    ``action`` sub-dicts are merged key by key) and ``render_mode``
    (``"rgb_array"`` or ``"human"``). Unknown options or config keys raise
    ``ConfigError``; an unknown name raises ``UnknownScenarioError``.
    """
    import gymnasium

    scenario = get_scenario(name)
    check_options(options)
    if seed is not None and (not isinstance(seed, int) or isinstance(seed, bool)):
        raise ConfigError(
            f"seed={seed!r} is not valid: it must be an integer or None; pass e.g. seed=0."
        )
    ensure_headless_video_driver(options.get("render_mode"))
    return gymnasium.make(scenario.env_id, seed=seed, **options)
