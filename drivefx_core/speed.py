"""Older import path of the runtime layer (:mod:`drivefx_core.runtime`): machine facts, timing,
the calibration cache and the speed decisions, split there by job. Every name this module
had is re-exported; new code imports :mod:`drivefx_core.runtime` (or its submodules).
"""

from __future__ import annotations

from drivefx_core.runtime import *  # noqa: F403
from drivefx_core.runtime import __all__  # noqa: F401
