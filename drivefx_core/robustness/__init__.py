"""Generalisation and robustness: trained trials evaluated on other scenarios and perturbed.

* :mod:`~drivefx_core.robustness.perturbations`: the perturbation suite (levels 0-3).
* :mod:`~drivefx_core.robustness.conditions`: a condition (scenario + perturbations) and
  the evaluation of one trial under it (``drivefx evaluate RUN --scenario --perturb``).
* :mod:`~drivefx_core.robustness.matrix`: the arms x conditions matrix of a study
  (``drivefx robustness STUDY``), resumable.
* :mod:`~drivefx_core.robustness.images`: example frames per perturbation and level.

docs/robustness.md describes every perturbation and statistic. Importing this
package loads no simulator, torch or matplotlib.
"""

from __future__ import annotations

from drivefx_core.robustness.conditions import Condition, evaluate_run_under, parse_condition
from drivefx_core.robustness.matrix import plan_robustness, read_matrix, run_robustness
from drivefx_core.robustness.perturbations import LEVELS, PERTURBATIONS, get_perturbation

__all__ = [
    "LEVELS",
    "PERTURBATIONS",
    "Condition",
    "evaluate_run_under",
    "get_perturbation",
    "parse_condition",
    "plan_robustness",
    "read_matrix",
    "run_robustness",
]
