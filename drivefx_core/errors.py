"""Errors drivefx raises for expected, user-fixable problems.

Every message names the thing, the reason and the fix in one line. The CLI
prints ``DrivefxError`` messages without a traceback; anything else is a bug.
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable


class DrivefxError(Exception):
    """Base class of every expected drivefx error (shown without traceback)."""


class UnknownNameError(DrivefxError, KeyError):
    """A name (extractor, scenario, option) that is not registered."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class UnknownExtractorError(UnknownNameError):
    """An extractor name that no plugin registered."""


class DuplicateExtractorError(DrivefxError):
    """Two plugins registered the same extractor name."""


class BrokenPluginError(DrivefxError):
    """The plugin that provides an extractor failed to load."""


class WeightsError(DrivefxError):
    """Pretrained weights are missing, corrupt, or do not fit the model."""


class ObservationSpaceError(DrivefxError, ValueError):
    """An observation space an extractor cannot consume."""


class ConfigError(DrivefxError, ValueError):
    """A configuration value, file or ``--set`` override that is not valid."""


def did_you_mean(name: str, choices: Iterable[str], n: int = 3) -> str:
    """Return ``" Did you mean: a, b?"`` for close matches of ``name``, or ``""``."""
    matches = difflib.get_close_matches(name, list(choices), n=n, cutoff=0.5)
    return f" Did you mean: {', '.join(matches)}?" if matches else ""


class UnknownScenarioError(UnknownNameError):
    """A scenario name that drivefx does not define."""
