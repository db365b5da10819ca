"""Kept for imports: the checks of a trial folder live in :mod:`drivefx_core.trialfolder.checks`."""

from drivefx_core.trialfolder.checks import (  # noqa: F401
    DAMAGED_DIR,
    TrialCheck,
    __all__,  # noqa: F401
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
