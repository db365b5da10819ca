"""``drivefx robustness STUDY``: every arm x condition, from per-seed scores, resumable.

Conditions: in-distribution (the trial's scenario, unperturbed), every other
scenario with the same action space, and every perturbation at levels 1-3 on the
trial's scenario (``--quick``: level 2 only). Each finished trial is evaluated
under each condition on its own fixed evaluation seeds (``--episodes N``: the
first N of them) with its deterministic flag.

Folder ``STUDY/robustness/``::

    cells/<arm>/seed_<k>/<condition>.json   one Evaluation per trial x condition, with the
                                            condition's parameters and the trial's fingerprint
    matrix.json, matrix.csv                 per arm x condition: IQM (and mean) over seeds with
                                            95% stratified-bootstrap CIs, drop vs in-distribution
    perturbations.png                       one example frame per perturbation and level

A cell is reused when its trial fingerprint, condition parameters and
deterministic flag match and it holds every requested seed (a subset is taken),
so a rerun recomputes nothing. The in-distribution cell is the trial's own
``evaluation.json`` when that covers the requested seeds.

Split by job, re-exported here: :mod:`~drivefx_core.robustness.plan` (what is evaluated),
:mod:`~drivefx_core.robustness.cells` (one cell, reused or computed),
:mod:`~drivefx_core.robustness.run` (the cells, here or in a process pool) and
:mod:`~drivefx_core.robustness.aggregate` (the matrix from the cells).
"""

from __future__ import annotations

from drivefx_core.robustness.aggregate import (
    CSV_FIELDS,
    MATRIX_FORMAT,
    METRICS,
    condition_from_id,
    read_matrix,
    write_matrix,
)
from drivefx_core.robustness.cells import (
    CELL_FORMAT,
    TrialJob,
    cached_cell,
    cell_path,
    run_trial_cells,
)
from drivefx_core.robustness.plan import (
    QUICK_LEVELS,
    ROBUSTNESS_DIR,
    RobustnessPlan,
    check_condition_static,
    default_conditions,
    plan_robustness,
)
from drivefx_core.robustness.run import run_robustness

__all__ = [
    "CELL_FORMAT",
    "CSV_FIELDS",
    "MATRIX_FORMAT",
    "METRICS",
    "QUICK_LEVELS",
    "ROBUSTNESS_DIR",
    "RobustnessPlan",
    "TrialJob",
    "cached_cell",
    "cell_path",
    "check_condition_static",
    "condition_from_id",
    "default_conditions",
    "plan_robustness",
    "read_matrix",
    "run_robustness",
    "run_trial_cells",
    "write_matrix",
]
