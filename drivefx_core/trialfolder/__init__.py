"""The trial folder: its file names, its checks, and :class:`TrialFolder`, the one reader and writer.

``names`` spells every file name; ``checks`` says whether a finished trial is
intact (checksums, what a rerun repairs); ``folder`` reads and writes the files
and opens a finished trial for every consumer (evaluate, robustness, report,
export) with the same checks.
"""

from drivefx_core.trialfolder.checks import (
    TrialCheck,
    check_trial,
    evaluation_problem,
    model_problem,
    model_timesteps,
    move_aside,
    read_json_file,
    rebuilt_status,
    sha256_file,
    status_problem,
    study_record_problem,
    usable_status,
)
from drivefx_core.trialfolder.folder import DamagedTrialError, FinishedTrial, TrialFolder
from drivefx_core.trialfolder.names import *  # noqa: F403  (the names are this package's API)
from drivefx_core.trialfolder.names import __all__ as _names

__all__ = [
    *_names,
    "DamagedTrialError",
    "FinishedTrial",
    "TrialCheck",
    "TrialFolder",
    "check_trial",
    "evaluation_problem",
    "model_problem",
    "model_timesteps",
    "move_aside",
    "read_json_file",
    "rebuilt_status",
    "sha256_file",
    "status_problem",
    "study_record_problem",
    "usable_status",
]
