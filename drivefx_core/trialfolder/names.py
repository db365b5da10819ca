"""The file names of a trial folder: the one place they are spelled.

``tests/test_trialfolder.py`` fails when one of these names appears as a string
literal anywhere else in drivefx_core: every reader and writer goes through
:class:`drivefx_core.trialfolder.TrialFolder` or these constants.
"""

from __future__ import annotations

CONFIG_FILE = "config.json"
STATUS_FILE = "status.json"
EVALUATION_FILE = "evaluation.json"
UNTRAINED_FILE = "evaluation_untrained.json"
MODEL_FILE = "model.zip"
VERSIONS_FILE = "versions.json"
COMMAND_FILE = "command.txt"
EVAL_CURVE_FILE = "eval_curve.csv"
PROGRESS_FILE = "progress.csv"
PROGRESS_BEFORE_FILE = "progress.resumed.csv"
ERROR_FILE = "error.txt"
#: learning diagnostics (drivefx_core.diagnostics): one row per update, and every layer now and then
DIAGNOSTICS_FILE = "diagnostics.csv"
DIAGNOSTICS_LAYERS_FILE = "diagnostics_layers.csv"
CHECKPOINT_DIR = "checkpoints"
DAMAGED_DIR = "damaged"

#: every name above: what the literal test looks for
TRIAL_FILE_NAMES: tuple[str, ...] = (
    CONFIG_FILE, STATUS_FILE, EVALUATION_FILE, UNTRAINED_FILE, MODEL_FILE, VERSIONS_FILE,
    COMMAND_FILE, EVAL_CURVE_FILE, PROGRESS_FILE, PROGRESS_BEFORE_FILE, ERROR_FILE,
    DIAGNOSTICS_FILE, DIAGNOSTICS_LAYERS_FILE,
)
#: the small files of a trial (no model, no checkpoints): what ``drivefx export`` copies
SMALL_FILES: tuple[str, ...] = (
    CONFIG_FILE, VERSIONS_FILE, STATUS_FILE, COMMAND_FILE, EVALUATION_FILE, UNTRAINED_FILE,
    EVAL_CURVE_FILE, PROGRESS_FILE, ERROR_FILE, DIAGNOSTICS_FILE, DIAGNOSTICS_LAYERS_FILE,
)
#: progress.csv's column of the trial's training seconds so far (periodic evaluation excluded,
#: earlier attempts included), one value per rollout: what `drivefx status` shows live
TRAIN_SECONDS_KEY = "time/train_seconds"
#: status.json states
RUNNING, DONE, FAILED, INTERRUPTED = "running", "done", "failed", "interrupted"

__all__ = [
    "CHECKPOINT_DIR", "COMMAND_FILE", "CONFIG_FILE", "DAMAGED_DIR", "DIAGNOSTICS_FILE",
    "DIAGNOSTICS_LAYERS_FILE", "DONE", "ERROR_FILE",
    "EVALUATION_FILE", "EVAL_CURVE_FILE", "FAILED", "INTERRUPTED", "MODEL_FILE", "PROGRESS_BEFORE_FILE",
    "PROGRESS_FILE", "RUNNING", "SMALL_FILES", "STATUS_FILE", "TRAIN_SECONDS_KEY", "TRIAL_FILE_NAMES",
    "UNTRAINED_FILE",
    "VERSIONS_FILE",
]
