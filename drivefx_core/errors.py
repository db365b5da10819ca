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


class DiskFullError(DrivefxError, OSError):
    """No space left (or a quota or file-size limit) while writing a run's files."""

    def __str__(self) -> str:  # the message alone, not OSError's "[Errno 28] ..."
        return self.strerror or super().__str__()


#: errno values that mean "the storage cannot take more", not a bug
DISK_FULL_ERRNOS = frozenset({28, 122, 27})  # ENOSPC, EDQUOT, EFBIG


def disk_full_cause(exc: BaseException | None) -> OSError | None:
    """The ``OSError`` for a full disk in ``exc`` or its causes/contexts, or ``None``."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if isinstance(exc, OSError) and exc.errno in DISK_FULL_ERRNOS:
            return exc
        exc = exc.__cause__ or exc.__context__
    return None


def disk_full_message(exc: OSError, where: str) -> str:
    """One line: what filled up, that nothing finished is lost, and the fix."""
    what = f" writing {exc.filename}" if getattr(exc, "filename", None) else ""
    return (
        f"no space left for {where} ({exc.strerror or 'disk full'}{what}); free some space and rerun "
        "the same command: finished trials and checkpoints are kept and it resumes from the last one."
    )


def file_in_the_way(exc: OSError) -> str | None:
    """One line for a path of the wrong kind (a folder where a file goes, or the reverse), or ``None``.

    Someone (or a crash) left a folder named like a file drivefx writes, or a file named
    like one of its folders: nothing to debug, only something to move.
    """
    if not isinstance(exc, IsADirectoryError | NotADirectoryError | FileExistsError):
        return None
    paths = [p for p in (exc.filename, getattr(exc, "filename2", None)) if p]
    where = f" ({' -> '.join(str(p) for p in paths)})" if paths else ""
    return (
        f"{exc.strerror or type(exc).__name__}{where}: a file or folder is in the way of one drivefx "
        "writes; move it away and rerun the same command (finished trials are kept)."
    )


def first_line(exc: BaseException) -> str:
    """The first line of an exception's message (``""`` when it has none): for one-line errors."""
    return (str(exc).strip().splitlines() or [""])[0]


def error_line(exc: BaseException) -> str:
    """``TypeName: first line`` of an exception, or only the type's name when it has no message."""
    first = first_line(exc)
    return f"{type(exc).__name__}: {first}" if first else type(exc).__name__


def did_you_mean(name: str, choices: Iterable[str], n: int = 3) -> str:
    """Return ``" Did you mean: a, b?"`` for close matches of ``name``, or ``""``."""
    matches = difflib.get_close_matches(name, list(choices), n=n, cutoff=0.5)
    return f" Did you mean: {', '.join(matches)}?" if matches else ""


class UnknownScenarioError(UnknownNameError):
    """A scenario name that drivefx does not define."""
