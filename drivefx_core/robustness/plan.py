"""What ``drivefx robustness STUDY`` will evaluate: the finished trials, the conditions, the seeds.

Conditions: in-distribution (the trial's scenario, unperturbed), every other scenario with
the same action space, and every perturbation at levels 1-3 on the trial's scenario
(``--quick``: level 2 only). :func:`plan_robustness` checks everything before a cell is
computed: a damaged, swapped or missing model is named in one line, an export is refused.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import drivefx_core.robustness.perturbations as P
from drivefx_core.errors import ConfigError
from drivefx_core.numbers import check_positive_int
from drivefx_core.report.data import load_study
from drivefx_core.robustness.conditions import (
    Condition,
    check_action_space,
    check_condition,
    compatible_scenarios,
    load_trial,
)
from drivefx_core.scenarios import get_scenario
from drivefx_core.study import export_source, is_export

ROBUSTNESS_DIR = "robustness"
QUICK_LEVELS = (2,)


@dataclass
class RobustnessPlan:
    """What a run will evaluate: trials, conditions, seeds per trial."""

    study: Path
    trials: list[dict[str, Any]]  # label, arm folder, seed, TrialRun
    conditions: list[Condition]
    episodes: int | None
    notices: list[str] = field(default_factory=list)

    @property
    def out(self) -> Path:
        return self.study / ROBUSTNESS_DIR

    @property
    def n_cells(self) -> int:
        return len(self.trials) * len(self.conditions)


def default_conditions(scenario: str, levels: Sequence[int] = (1, 2, 3),
                       perturb: Sequence[str] = (), scenarios: Sequence[str] | None = None,
                       ) -> tuple[list[Condition], list[str]]:
    """In-distribution, compatible scenarios and perturbation x level (filtered); and notices.

    ``perturb``: names (all their ``levels``) or ``name=level``; ``scenarios``: target
    names. With either filter, only the conditions it names (plus in-distribution).
    """
    notices: list[str] = []
    out = [Condition()]
    filtered = bool(perturb) or scenarios is not None
    wanted_sc = compatible_scenarios(scenario) if not filtered else []
    for s in scenarios or []:
        name = get_scenario(s).name
        check_condition_static(scenario, name)
        if name != scenario and name not in wanted_sc:
            wanted_sc.append(name)
    out += [Condition(s) for s in wanted_sc]
    items: list[tuple[str, int]] = []
    if not filtered:
        items = [(n, lv) for n in P.PERTURBATIONS for lv in levels]
    for text in perturb:
        if "=" in str(text):
            items.append(P.parse_perturb(text))
        else:
            P.get_perturbation(str(text))
            items += [(str(text), lv) for lv in levels]
    for name, lv in items:
        p = P.get_perturbation(name)
        if p.scenarios is not None and scenario not in p.scenarios:
            note = f"{name} is defined for {', '.join(p.scenarios)} only: skipped on {scenario}."
            if note not in notices:
                notices.append(note)
            continue
        c = Condition(None, ((name, lv),))
        if c not in out:
            out.append(c)
    return out, notices


def check_condition_static(trial_scenario: str, target: str) -> None:
    """An incompatible target scenario is refused before anything loads."""
    check_action_space(trial_scenario, target, "the study was", "its policies")


def plan_robustness(
    study: str | os.PathLike,
    *,
    episodes: int | None = None,
    perturb: Sequence[str] = (),
    scenarios: Sequence[str] | None = None,
    quick: bool = False,
) -> RobustnessPlan:
    """Validate the study and the filters and list trials x conditions; nothing runs."""
    check_positive_int(episodes, "--episodes", none=True)
    data = load_study(study)
    trials = []
    skipped: list[str] = []
    for arm in data.arms:
        for t in arm.trials:
            if is_export(data.path):
                continue  # results only: refused below, naming the source
            if not (t.done or t.state == "incomplete"):
                skipped.append(f"{arm.label} seed {t.seed} skipped: {t.reason}")
            else:
                try:  # the checks compare runs, the model's checksum included (DM19, DM21)
                    trials.append({"label": arm.label, "folder": arm.folder, "seed": t.seed,
                                   "trial": load_trial(t.folder)})
                except ConfigError as exc:  # named, and the other trials still run (DM20)
                    skipped.append(f"{arm.label} seed {t.seed} skipped: {exc}")
    if not trials and is_export(data.path):
        raise ConfigError(
            f"study {str(data.path)!r} is an export (results only, no models); run the robustness "
            f"matrix on {export_source(data.path)!r}, then export it again."
        )
    if not trials:
        why = f" ({skipped[0]})" if skipped else ""
        raise ConfigError(
            f"study {str(data.path)!r} has no finished trial with an intact model.zip{why}; run its compare first."
        )
    scenario = trials[0]["trial"].scenario
    levels = QUICK_LEVELS if quick else (1, 2, 3)
    conditions, notices = default_conditions(scenario, levels, perturb, scenarios)
    for t in trials:
        for c in conditions:
            check_condition(t["trial"], c)
    n_eval = trials[0]["trial"].config.eval.episodes
    if episodes is not None and episodes > n_eval:
        raise ConfigError(
            f"--episodes {episodes} is more than the trials' {n_eval} evaluation episodes; pass at most {n_eval}."
        )
    return RobustnessPlan(data.path, trials, conditions, episodes, skipped + notices)
