"""Headless, real rendering for highway-env image observations.

Nothing here imports pygame or highway_env, so it is safe to import anywhere.

Two traps this module removes (see docs/scenarios.md, "Headless rendering"):

* ``SDL_VIDEODRIVER=dummy`` makes highway-env's ``EnvViewer`` disable itself, so
  every image observation is silently all zeros. :func:`ensure_headless_video_driver`
  replaces ``dummy`` (and an unset variable) with ``offscreen`` before any viewer is
  created; ``offscreen`` draws into memory and never opens a window.
* highway-env's default grey weights map the yellow ego (200, 200, 0) to 177 and
  the blue opponents (100, 200, 255) to 176. :data:`GREY_WEIGHTS` keeps ego,
  opponents, road and lane markings about 50 grey levels apart.
* SDL, when pygame's display initialises, installs its own SIGTERM/SIGINT handlers
  where the handler is still the default and turns the signal into an SDL_QUIT
  event nobody reads: ``timeout``, Slurm, Kubernetes and Ray could not stop a run.
  :func:`ensure_headless_video_driver` sets ``SDL_NO_SIGNAL_HANDLERS=1`` first, so
  signals stay Python's (``drivefx_core.interrupt`` turns them into a clean stop).
"""

from __future__ import annotations

import logging
import os

logger = logging.getLogger("drivefx.scenarios")

#: RGB weights of the grey conversion (dot product, sums to 1 so greys stay grey).
#: grey = (R + G) / 2: ego yellow -> 200, opponent blue -> 150, road -> 100,
#: lane markings -> 255, vehicle outlines -> 60.
GREY_WEIGHTS: tuple[float, float, float] = (0.5, 0.5, 0.0)

#: Colours drivefx paints every vehicle with (highway-env's own palette).
EGO_COLOR: tuple[int, int, int] = (200, 200, 0)  # VehicleGraphics.YELLOW
OPPONENT_COLOR: tuple[int, int, int] = (100, 200, 255)  # VehicleGraphics.BLUE
ROAD_COLOR: tuple[int, int, int] = (100, 100, 100)  # WorldSurface.GREY (whole background)
MARKING_COLOR: tuple[int, int, int] = (255, 255, 255)  # WorldSurface.WHITE

HEADLESS_DRIVER = "offscreen"
#: SDL hint (read from the environment at ``SDL_Init``): leave signal handlers alone.
NO_SIGNAL_HANDLERS = "SDL_NO_SIGNAL_HANDLERS"


def grey_level(
    rgb: tuple[int, int, int], weights: tuple[float, float, float] = GREY_WEIGHTS
) -> int:
    """Grey value highway-env's ``GrayscaleObservation`` gives ``rgb`` with ``weights``."""
    value = sum(c * w for c, w in zip(rgb, weights, strict=True))
    return int(min(max(value, 0.0), 255.0))


def ensure_headless_video_driver(render_mode: str | None = None) -> str | None:
    """Make SDL render for real without a display; return the driver now in effect.

    * ``SDL_VIDEODRIVER=dummy`` is replaced by ``offscreen`` with a warning: with
      ``dummy`` highway-env draws nothing and observations are all zeros.
    * an unset variable becomes ``offscreen`` unless ``render_mode == "human"``
      (a window was asked for, so SDL may pick a real display).
    * any other value is left alone.
    * ``SDL_NO_SIGNAL_HANDLERS`` defaults to ``1`` (SDL would swallow SIGTERM).

    Call it before the first highway-env viewer is created (``make_env`` and the
    drivefx env constructors do). The variable is process-wide.
    """
    os.environ.setdefault(NO_SIGNAL_HANDLERS, "1")  # inherited by SubprocVecEnv workers too
    current = os.environ.get("SDL_VIDEODRIVER")
    if current == "dummy":
        logger.warning(
            "SDL_VIDEODRIVER=dummy makes highway-env render all-black observations; "
            "drivefx set SDL_VIDEODRIVER=%s instead (unset it or set it to %s yourself "
            "to silence this warning).",
            HEADLESS_DRIVER,
            HEADLESS_DRIVER,
        )
        os.environ["SDL_VIDEODRIVER"] = HEADLESS_DRIVER
    elif current is None and render_mode != "human":
        os.environ["SDL_VIDEODRIVER"] = HEADLESS_DRIVER
    return os.environ.get("SDL_VIDEODRIVER")
