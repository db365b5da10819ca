"""The plan of a study and its record, ``study.json`` (arms, seeds, trials, commands)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from drivefx_core.config import Config
from drivefx_core.provenance import (
    atomic_write_json,
    fingerprint,
    now_iso,
    read_json,
    versions,
)
from drivefx_core.study.folders import STUDY_FILE, STUDY_FORMAT
from drivefx_core.trial import (
    TrialSpec,
    is_done,
)
from drivefx_core.trialfolder.checks import move_aside, study_record_problem


@dataclass
class Arm:
    """One summary row: an extractor, with or without pretrained weights."""

    label: str
    extractor: str
    pretrained: bool
    folder: str
    #: how the arm's "auto" speed options were made concrete (None: none was "auto")
    speed_decision: dict[str, Any] | None = None
    #: the signal check at planning (:mod:`drivefx_core.signalcheck`; None: not measured)
    signal: dict[str, Any] | None = None
    #: parameters, FLOPs and batch-1 latency measured at planning (:mod:`drivefx_core.study.cost`;
    #: None: not measured, as in studies planned before drivefx recorded it)
    cost: dict[str, Any] | None = None


@dataclass
class StudyPlan:
    out: Path
    config: Config  # resolved (n_steps/batch_size fitted to the run)
    arms: list[Arm]
    seeds: list[int]
    specs: list[TrialSpec]
    notices: list[str] = field(default_factory=list)
    settings: dict[str, Any] = field(default_factory=dict)
    command: list[str] = field(default_factory=list)
    repairs: list[str] = field(default_factory=list)  # one line per file a rerun repaired
    recovered: dict[str, Any] = field(default_factory=dict)  # study.json rebuilt from trial folders

    @property
    def pending(self) -> list[TrialSpec]:
        return [s for s in self.specs if not is_done(s.out)]


def recorded_speed_decisions(out: Path) -> dict[str, dict[str, Any]]:
    """The per-arm speed decisions an existing study.json holds (label -> decision)."""
    old = read_json(out / STUDY_FILE) if out.is_dir() else None
    if study_record_problem(old):
        return {}
    return {a["label"]: a["speed_decision"] for a in old.get("arms", [])
            if isinstance(a, dict) and a.get("speed_decision") and "label" in a}


def recorded_costs(out: Path) -> dict[str, dict[str, Any]]:
    """The per-arm costs an existing study.json holds (label -> cost), measured when it was planned."""
    old = read_json(out / STUDY_FILE) if out.is_dir() else None
    if study_record_problem(old):
        return {}
    return {a["label"]: a["cost"] for a in old.get("arms", [])
            if isinstance(a, dict) and isinstance(a.get("cost"), dict) and "error" not in a["cost"]
            and "label" in a}


def write_study_record(plan: StudyPlan) -> dict[str, Any]:
    """Create or extend ``study.json`` (arms, seeds and trials are the union over runs)."""
    path = plan.out / STUDY_FILE
    old = read_json(path)
    if study_record_problem(old):
        if path.exists():  # damaged (plan_study checked the trial folders): keep it aside

            move_aside(plan.out, STUDY_FILE)
        old = plan.recovered
    arms = {a["label"]: a for a in old.get("arms", [])}
    for a in plan.arms:
        rec = arms.setdefault(a.label, asdict(a))
        if a.speed_decision and not rec.get("speed_decision"):
            rec["speed_decision"] = a.speed_decision
        had = rec.get("cost")
        if a.cost is not None and (not isinstance(had, dict) or "error" in had):
            rec["cost"] = a.cost  # measured once: a rerun keeps the first measurement
        if a.signal is not None:  # the latest planning's measurement
            rec["signal"] = a.signal
    trials = {(t["label"], t["seed"]): t for t in old.get("trials", [])}
    for s in plan.specs:
        trials.setdefault(
            (s.label, s.seed),
            {"label": s.label, "extractor": s.extractor, "seed": s.seed,
             "folder": str(Path(s.out).relative_to(plan.out)), "fingerprint": s.fingerprint},
        )
    seeds = sorted(set(old.get("seeds", [])) | set(plan.seeds))
    record = {
        "format": STUDY_FORMAT,
        "created": old.get("created", now_iso()),
        "updated": now_iso(),
        "scenario": plan.config.env.scenario,
        "steps": plan.config.train.steps,
        "arms": list(arms.values()),
        "seeds": seeds,
        "trials": sorted(trials.values(), key=lambda t: (list(arms).index(t["label"]), t["seed"])),
        "settings_fingerprint": fingerprint(plan.settings),
        "settings": plan.settings,
        "notices": sorted(set(old.get("notices", [])) | set(plan.notices)),
        "config": plan.config.to_dict(),
        "commands": [*old.get("commands", []), {"time": now_iso(), "argv": plan.command}],
        "versions": versions(),
    }
    atomic_write_json(path, record)
    return record


def last_compare_command(record: dict[str, Any]) -> str | None:
    """The last ``drivefx compare`` command that ran the study ``record`` (study.json), as a shell
    line: rerun it to go on with the study (None: the record holds no compare)."""
    import shlex

    cmds = [c for c in record.get("commands", []) if isinstance(c, dict) and c.get("argv")]
    argv = [str(a) for a in cmds[-1]["argv"]] if cmds else []
    return f"drivefx {shlex.join(argv[1:])}" if len(argv) > 1 and argv[1] == "compare" else None

