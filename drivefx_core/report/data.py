"""Read a study folder for the report: arms, trials, their evaluations and curves.

Nothing here trains or loads a model. A trial that is missing, unfinished, failed
or unreadable is kept as a :class:`TrialData` whose ``state`` and ``reason`` say
why, so the report can name it instead of breaking.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from drivefx_core.config import Config
from drivefx_core.errors import ConfigError
from drivefx_core.provenance import read_csv, read_json
from drivefx_core.trialfolder import (
    CONFIG_FILE,
    EVAL_CURVE_FILE,
    MODEL_FILE,
    PROGRESS_FILE,
    STATUS_FILE,
    VERSIONS_FILE,
    DamagedTrialError,
    TrialFolder,
)

STUDY_FILE = "study.json"
EXPORT_FILE = "export.json"  # drivefx_core.study.folders.EXPORT_FILE (a layer above: not imported)
STEP_KEY = "time/total_timesteps"
TRAIN_RETURN_KEY = "rollout/ep_rew_mean"

#: version keys shown in the report (versions.json of every trial); ``cpu`` too, since
#: another CPU trains the same trial to other numbers (trials before drivefx recorded it
#: have none)
VERSION_KEYS = ("python", "torch", "torchvision", "stable_baselines3", "highway_env", "gymnasium",
                "numpy", "drivefx", "drivefx_commit", "timm", "cuda", "cpu")


@dataclass
class TrialData:
    """One (arm, seed) trial as found on disk.

    ``state``: ``done`` (status done and a readable ``evaluation.json`` with episodes),
    ``failed``, ``running`` (unfinished: running now or killed), ``incomplete`` (status
    says done but a file fails :meth:`TrialFolder.open_finished`: the evaluation is
    missing, unreadable or changed since it was written, the config changed) or
    ``missing`` (no status). ``warnings``: what is unreadable in a finished trial
    (its curves), named in the report.
    """

    label: str
    extractor: str
    seed: int
    folder: Path
    rel_folder: str
    state: str
    reason: str | None = None
    status: dict[str, Any] = field(default_factory=dict)
    config: dict[str, Any] | None = None
    versions: dict[str, Any] | None = None
    evaluation: dict[str, Any] | None = None
    train_curve: list[tuple[float, float]] = field(default_factory=list)  # (steps, return)
    eval_curve: list[tuple[float, float, float]] = field(default_factory=list)  # (steps, return, survival)
    warnings: list[str] = field(default_factory=list)

    @property
    def done(self) -> bool:
        return self.state == "done"

    @property
    def episodes(self) -> list[dict[str, Any]]:
        return list((self.evaluation or {}).get("per_episode") or [])

    @property
    def model_path(self) -> Path | None:
        p = self.folder / MODEL_FILE
        return p if p.is_file() else None


@dataclass
class ArmData:
    """One arm (a summary row): an extractor, from scratch or pretrained, and its trials."""

    label: str
    extractor: str
    pretrained: bool
    folder: str
    trials: list[TrialData] = field(default_factory=list)

    @property
    def done(self) -> list[TrialData]:
        return [t for t in self.trials if t.done]

    @property
    def not_done(self) -> list[TrialData]:
        return [t for t in self.trials if not t.done]

    def extractor_kwargs(self, study_config: dict[str, Any] | None = None) -> dict[str, Any]:
        """The extractor options the arm trained with (a trial's config.json, else the study's)."""
        for t in self.trials:
            if t.config and isinstance(t.config.get("extractor_kwargs"), dict):
                return dict(t.config["extractor_kwargs"])
        if study_config:
            cfg = Config.from_dict(study_config)
            return cfg.extractor_kwargs(self.extractor, pretrained=True if self.pretrained else None)
        return {}


@dataclass
class StudyData:
    path: Path
    record: dict[str, Any]
    arms: list[ArmData]

    def _from_trials(self, key: str) -> Any:
        """``key`` of the finished trials' config.json when they agree, else ``None``."""
        vals = {t.config.get(key) for t in self.trials if t.done and t.config}
        return vals.pop() if len(vals) == 1 else None

    @property
    def scenario(self) -> str:
        """The trials' scenario (study.json's header only when no trial says): DM09r."""
        return str(self._from_trials("scenario") or self.record.get("scenario", "?"))

    @property
    def steps(self) -> int:
        return int(self._from_trials("steps") or self.record.get("steps", 0) or 0)

    def header_mismatches(self) -> list[str]:
        """Where study.json's header disagrees with the finished trials' config.json."""
        out = []
        for key in ("scenario", "steps"):
            mine, theirs = self.record.get(key), self._from_trials(key)
            if theirs is not None and mine != theirs:
                out.append(f"study.json says {key} {mine!r} but its finished trials' config.json say "
                           f"{theirs!r}; the report uses the trials' (rerun the compare to rewrite study.json)")
        return out

    @property
    def seeds(self) -> list[int]:
        return [int(s) for s in self.record.get("seeds", [])]

    @property
    def config(self) -> dict[str, Any]:
        return dict(self.record.get("config") or {})

    @property
    def eval_settings(self) -> dict[str, Any]:
        ev = self.config.get("eval", {})
        return {
            "episodes": ev.get("episodes"),
            "first_seed": ev.get("first_seed"),
            "deterministic": ev.get("deterministic", True),
        }

    @property
    def trials(self) -> list[TrialData]:
        return [t for a in self.arms for t in a.trials]

    @property
    def missing(self) -> list[TrialData]:
        return [t for t in self.trials if not t.done]

    def versions(self) -> dict[str, list[str]]:
        """Each version key -> the distinct values over the trials (study.json's if none)."""
        out: dict[str, list[str]] = {}
        sources = [t.versions for t in self.trials if t.versions] or [self.record.get("versions") or {}]
        for key in VERSION_KEYS:
            vals: list[str] = []
            for v in sources:
                if key in v:
                    s = "none" if v[key] is None else str(v[key])
                    if s not in vals:
                        vals.append(s)
            if vals:
                out[key] = vals
        return out


def _float(x: Any) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return math.nan
    return v


def read_csv_rows(path: Path) -> list[dict[str, str]]:
    """The rows of a trial's CSV log, short rows kept (their missing cells read as NaN)."""
    return read_csv(path, complete_rows=False)[1]


def read_train_curve(folder: Path) -> list[tuple[float, float]]:
    """``(steps, rollout/ep_rew_mean)`` from SB3's progress.csv (rows without a return skipped)."""
    out = []
    for r in read_csv_rows(folder / PROGRESS_FILE):
        s, v = _float(r.get(STEP_KEY)), _float(r.get(TRAIN_RETURN_KEY))
        if math.isfinite(s) and math.isfinite(v):
            out.append((s, v))
    return sorted(out)


def read_eval_curve(folder: Path) -> list[tuple[float, float, float]]:
    """``(steps, mean_return, mean_survival_s)`` of eval_curve.csv (periodic and final rows)."""
    out = []
    for r in read_csv_rows(folder / EVAL_CURVE_FILE):
        s, ret, surv = _float(r.get("timesteps")), _float(r.get("mean_return")), _float(r.get("mean_survival_s"))
        if math.isfinite(s) and math.isfinite(ret):
            out.append((s, ret, surv))
    return sorted(out)


def _load_trial(study_dir: Path, label: str, extractor: str, t: dict[str, Any],
                export_of: str | None = None) -> TrialData:
    rel = str(t.get("folder") or f"{label}/seed_{t.get('seed')}")
    folder = study_dir / rel
    td = TrialData(label=label, extractor=extractor, seed=int(t.get("seed", -1)), folder=folder,
                   rel_folder=rel, state="missing")
    if not folder.is_dir():
        td.reason = f"trial folder {rel} does not exist (never started)"
        return td
    td.status = read_json(folder / STATUS_FILE) or {}
    td.config = read_json(folder / CONFIG_FILE)
    td.versions = read_json(folder / VERSIONS_FILE)
    td.train_curve = read_train_curve(folder)
    td.eval_curve = read_eval_curve(folder)
    for name, curve in ((PROGRESS_FILE, td.train_curve), (EVAL_CURVE_FILE, td.eval_curve)):
        if (folder / name).exists() and not curve:  # DM27: a curve dropped silently reads as "no data"
            td.warnings.append(f"{label} seed {td.seed}: {name} is unreadable or holds no curve rows; "
                               "its learning curve is left out")
    state = td.status.get("state")
    if not td.status:
        td.reason = f"no readable {STATUS_FILE} (never started or deleted)"
    elif state == "failed":
        td.state = "failed"
        td.reason = td.status.get("error") or "failed (no error recorded; see error.txt)"
    elif state == "done":
        try:  # the checks compare runs: a changed evaluation.json is not published (DM14r)
            finished = TrialFolder(folder).open_finished(model=False, export_of=export_of)
        except DamagedTrialError as exc:
            td.state, td.reason = "incomplete", str(exc).rstrip(".")
        else:
            td.state, td.evaluation = "done", finished.evaluation
    else:
        td.state = "running"
        phase = td.status.get("phase") or "?"
        steps = td.status.get("timesteps")
        td.reason = (f"not finished (state {state or '?'}, phase {phase}, {steps} steps): still running "
                     "or interrupted; rerun the compare command to resume it")
    return td


def load_study(path: str | os.PathLike) -> StudyData:
    """Read the study folder ``path``; ``ConfigError`` (one line) if it is not one."""
    p = Path(path).expanduser()
    if not p.exists():
        raise ConfigError(f"study {str(p)!r} does not exist; pass a study folder (it holds {STUDY_FILE}).")
    if not p.is_dir():
        raise ConfigError(f"study {str(p)!r} is not a folder; pass a study folder (it holds {STUDY_FILE}).")
    record = read_json(p / STUDY_FILE)
    if not isinstance(record, dict):
        if (p / CONFIG_FILE).is_file():
            raise ConfigError(
                f"{str(p)!r} is a trial folder, not a study; pass the study folder above it "
                f"(the one with {STUDY_FILE})."
            )
        what = "unreadable" if (p / STUDY_FILE).exists() else "missing"
        raise ConfigError(f"{str(p)!r} is not a study folder ({STUDY_FILE} {what}); "
                          "pass the --out folder of a drivefx compare.")
    export = read_json(p / EXPORT_FILE)
    export_of = str(export.get("source") or p) if isinstance(export, dict) else None
    arms = []
    for a in record.get("arms", []):
        label = a.get("label") or a.get("extractor", "?")
        arm = ArmData(label=label, extractor=a.get("extractor", label),
                      pretrained=bool(a.get("pretrained")), folder=a.get("folder", label))
        trials = sorted((t for t in record.get("trials", []) if t.get("label") == label),
                        key=lambda t: int(t.get("seed", 0)))
        arm.trials = [_load_trial(p, label, arm.extractor, t, export_of) for t in trials]
        arms.append(arm)
    return StudyData(path=p, record=record, arms=arms)


__all__ = ["ArmData", "StudyData", "TrialData", "load_study", "read_eval_curve", "read_train_curve"]
