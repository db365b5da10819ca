"""One trial: train PPO with one extractor and one seed, evaluate it, write its folder.

:func:`run_trial` is self-contained (a :class:`TrialSpec` of plain data in, a
:class:`TrialResult` of plain data out), so an executor may run it in another
process or on another machine and get the same folder::

    <trial>/config.json      resolved config, extractor kwargs, seeds, fingerprint, notices
    <trial>/versions.json    python, torch, SB3, highway-env, gymnasium, drivefx, plugins
    <trial>/command.txt      the command line of every attempt, one per line
    <trial>/status.json      state running|done|failed|interrupted, error, timings, attempts
    <trial>/progress.csv     SB3 logger (CSV); TensorBoard events next to it
    <trial>/eval_curve.csv   evaluation vs steps: untrained (step 0), periodic, final
    <trial>/checkpoints/     step_<N>.zip (+ .json meta), written atomically
    <trial>/model.zip        the final model
    <trial>/evaluation.json  final evaluation (evaluation.Evaluation.to_dict())
    <trial>/evaluation_untrained.json  the same races with the step-0 network (drivefx_core.baselines)
    <trial>/error.txt        traceback of the last failure, if any

Resume: a trial whose ``status.json`` says ``done`` and that has
``evaluation.json`` is skipped. Any other trial restarts from its newest
checkpoint (``PPO.load`` + ``learn(reset_num_timesteps=False)`` up to the
target steps), or from scratch if it has none. A trial folder made with other
settings (a different fingerprint) is refused, never overwritten.

The package, one job a module (it was one module, ``trial.py``, until issue #26):

* :mod:`~drivefx_core.trial.spec`: :class:`TrialSpec` (plain data and its fingerprint),
  :func:`make_trial_spec`, :func:`arm_label`, :func:`arm_folder`, :func:`train_env_seed`;
* :mod:`~drivefx_core.trial.folder_check`: :func:`check_trial_folder`, which refuses a folder
  that holds something else;
* :mod:`~drivefx_core.trial.results`: :class:`TrialResult`, :func:`read_result`,
  :func:`is_done`, :func:`finished_result`, :func:`checkpoints`;
* :mod:`~drivefx_core.trial.csvlogs`: ``eval_curve.csv``'s columns and the logs across a resume;
* :mod:`~drivefx_core.trial.callbacks`: the SB3 callbacks (:class:`AtomicCheckpoint`,
  :class:`PeriodicEval`) and their :class:`Clock`;
* :mod:`~drivefx_core.trial.attempt`: one attempt in named steps (``_TrialRun``);
* :mod:`~drivefx_core.trial.run`: :func:`run_trial`, which skips, repairs or runs.

This ``__init__`` only re-exports: every public name ``drivefx_core.trial`` had as one
module stays importable from it, with the same ``__all__`` (executors, the study, tests,
benchmarks and Ray workers import from here), the trial file names it re-exported from
:mod:`drivefx_core.trialfolder` included. No file records an import path of
this package (a saved model names ``drivefx_core.extractor.DrivefxExtractor``; specs and
results travel as plain data), so committed studies read as before.
"""

from drivefx_core.errors import DrivefxError
from drivefx_core.trial.attempt import FORMAT_VERSION  # noqa: F401  (importable as before, not in __all__)
from drivefx_core.trial.callbacks import (  # noqa: F401  (importable as before, not in __all__)
    AtomicCheckpoint,
    Clock,
    PeriodicEval,
)
from drivefx_core.trial.csvlogs import CURVE_KEPT  # noqa: F401  (importable as before, not in __all__)
from drivefx_core.trial.folder_check import check_trial_folder
from drivefx_core.trial.results import (
    TrialResult,
    checkpoints,
    finished_result,
    is_done,
    read_result,
)
from drivefx_core.trial.run import run_trial
from drivefx_core.trial.spec import (
    TrialSpec,
    arm_folder,
    arm_label,
    make_trial_spec,
    train_env_seed,
)
from drivefx_core.trialfolder import (  # noqa: F401  (the file names: re-exported for older imports)
    CHECKPOINT_DIR,
    COMMAND_FILE,
    CONFIG_FILE,
    DIAGNOSTICS_FILE,
    DIAGNOSTICS_LAYERS_FILE,
    ERROR_FILE,
    EVAL_CURVE_FILE,
    EVALUATION_FILE,
    MODEL_FILE,
    PROGRESS_BEFORE_FILE,
    PROGRESS_FILE,
    STATUS_FILE,
    UNTRAINED_FILE,
    VERSIONS_FILE,
    TrialFolder,
    check_trial,
    move_aside,
    rebuilt_status,
    sha256_file,
    usable_status,
)

__all__ = [
    "finished_result",
    "DrivefxError",
    "TrialResult",
    "TrialSpec",
    "arm_folder",
    "arm_label",
    "check_trial_folder",
    "checkpoints",
    "is_done",
    "make_trial_spec",
    "read_result",
    "run_trial",
    "train_env_seed",
]
