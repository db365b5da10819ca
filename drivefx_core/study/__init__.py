"""Studies: every (extractor, seed) trial of a comparison, resumable, and their summary.

Python API (what ``drivefx train`` / ``drivefx compare`` call)::

    from drivefx_core.study import compare
    summary = compare(["nature_cnn", "sam_msnet"], steps=20_000, seeds=3, scenario="paper",
                      out="studies/demo", overrides={"ppo.n_steps": 512})
    print(summary.to_markdown())

Folder of a study::

    <out>/study.json            settings, fingerprint, arms, seeds, trials, every command line
    <out>/summary.csv|.md       one row per extractor (arm): seeds done, return and survival
                                mean with a 95% stratified-bootstrap interval over seeds (the
                                report's method; none below 3 seeds), crash/off-road rates, time
    <out>/<arm>/seed_<k>/       one trial folder each (see drivefx_core.trial)

Rules for a rerun into an existing folder: finished trials are skipped, the others
resume from their last checkpoint. The settings that decide results (everything but
``study.*`` and the cosmetic ``train.progress``/``checkpoint_freq``/``keep_checkpoints``/
``torch_threads``) must be identical, otherwise the run is refused before training;
with identical settings new extractors or seeds may be added to the study.

The package, one job per module:

* :mod:`~drivefx_core.study.settings` -- config assembly (``build_config``, ``study_settings``);
* :mod:`~drivefx_core.study.folders` -- the folder's file names and output-path checks;
* :mod:`~drivefx_core.study.validate` -- extractor validation before anything trains;
* :mod:`~drivefx_core.study.record` -- ``StudyPlan``, ``Arm`` and ``study.json``;
* :mod:`~drivefx_core.study.resume` -- the lock and what a rerun may change;
* :mod:`~drivefx_core.study.plan` -- ``plan_study`` and ``plan_train``;
* :mod:`~drivefx_core.study.run` -- ``run_study``, ``compare``, ``train``;
* :mod:`~drivefx_core.study.summary` -- statistics and formatting of the summary;
* :mod:`~drivefx_core.study.evaluate` -- ``evaluate_run`` (``drivefx evaluate``).
"""

from __future__ import annotations

from drivefx_core.config import PAPER_EXTRACTORS
from drivefx_core.executors import Executor, LocalExecutor
from drivefx_core.study.evaluate import evaluate_run
from drivefx_core.study.folders import (
    EXPORT_FILE,
    LOCK_FILE,
    STUDY_FILE,
    STUDY_FORMAT,
    SUMMARY_CSV,
    SUMMARY_MD,
    check_out_arg,
    check_out_dir,
    default_study_dir,
    export_source,
    is_export,
)
from drivefx_core.study.plan import plan_study, plan_train
from drivefx_core.study.record import Arm, StudyPlan, write_study_record
from drivefx_core.study.resume import _host, check_existing_study, study_lock
from drivefx_core.study.run import compare, run_study, train
from drivefx_core.study.settings import ConfigSource, build_config, study_settings
from drivefx_core.study.summary import (
    MIN_SEEDS_FOR_INTERVAL,
    Summary,
    SummaryRow,
    mean_ci,
    seed_interval,
    summarize,
    t95,
)
from drivefx_core.study.validate import check_memory, check_model_memory, validate_extractor

__all__ = [
    "EXPORT_FILE",
    "LOCK_FILE",
    "MIN_SEEDS_FOR_INTERVAL",
    "PAPER_EXTRACTORS",
    "STUDY_FILE",
    "STUDY_FORMAT",
    "SUMMARY_CSV",
    "SUMMARY_MD",
    "Arm",
    "ConfigSource",
    "Executor",
    "LocalExecutor",
    "StudyPlan",
    "Summary",
    "SummaryRow",
    "_host",
    "build_config",
    "check_existing_study",
    "check_out_arg",
    "check_out_dir",
    "compare",
    "default_study_dir",
    "evaluate_run",
    "export_source",
    "is_export",
    "mean_ci",
    "plan_study",
    "plan_train",
    "run_study",
    "seed_interval",
    "study_lock",
    "study_settings",
    "summarize",
    "t95",
    "train",
    "check_memory",
    "check_model_memory",
    "validate_extractor",
    "write_study_record",
]
