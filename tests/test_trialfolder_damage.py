"""Issue 26's DM/X cases: every consumer of a finished trial runs the checks compare runs.

The newcomer pass (shared/notes/newcomer-pass-2026-12-20.md) found robustness,
report and export trusting files that ``compare`` and ``evaluate`` refuse. Each
case here damages a copy of the session's tiny trained study and checks the
consumer now names the file, the reason and the repair in one line.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from drivefx_core.errors import ConfigError
from drivefx_core.export import export_study
from drivefx_core.report.build import _warnings
from drivefx_core.report.data import load_study
from drivefx_core.report.stats import metric_stats
from drivefx_core.robustness.matrix import plan_robustness
from drivefx_core.study.evaluate import evaluate_run
from drivefx_core.trialfolder import (
    CONFIG_FILE,
    EVALUATION_FILE,
    MODEL_FILE,
    PROGRESS_FILE,
    STATUS_FILE,
    DamagedTrialError,
    TrialFolder,
)


@pytest.fixture
def study(tiny_robust_study, tmp_path):
    out = tmp_path / "study"
    shutil.copytree(tiny_robust_study, out, ignore=shutil.ignore_patterns("robustness", "report"))
    return out


def _trial(study: Path, arm: str = "nature_cnn", seed: int = 0) -> Path:
    return study / arm / f"seed_{seed}"


def _one_line(text: str) -> str:
    assert "\n" not in text and "Traceback" not in text, text
    return text


def _skipped(plan) -> list[str]:
    return [n for n in plan.notices if "skipped" in n]


def test_dm19_truncated_model_is_skipped_by_robustness_in_one_line(study):
    model = _trial(study) / MODEL_FILE
    model.write_bytes(model.read_bytes()[:5000])
    plan = plan_robustness(study, perturb=["noise=1"], episodes=1)
    (line,) = _skipped(plan)
    assert "nature_cnn seed 0 skipped" in _one_line(line) and "model.zip" in line
    assert "checksum differs" in line and "rerun the train/compare" in line
    assert {(t["label"], t["seed"]) for t in plan.trials} == {("nature_cnn", 1), ("sam_msnet", 0), ("sam_msnet", 1)}


def test_dm21_swapped_model_is_refused_by_robustness(study):
    shutil.copy2(_trial(study, "sam_msnet") / MODEL_FILE, _trial(study) / MODEL_FILE)
    plan = plan_robustness(study, perturb=["noise=1"], episodes=1)
    (line,) = _skipped(plan)
    assert "nature_cnn seed 0" in _one_line(line) and "changed since it was written" in line
    assert ("nature_cnn", 0) not in {(t["label"], t["seed"]) for t in plan.trials}


def test_dm20_missing_model_names_the_skipped_trial(study):
    (_trial(study) / MODEL_FILE).unlink()
    (line,) = _skipped(plan_robustness(study, perturb=["noise=1"], episodes=1))
    assert "nature_cnn seed 0 skipped" in line and "model.zip' is missing" in line and "retrains" in line


def _tamper_evaluation(trial: Path) -> None:
    ev = json.loads((trial / EVALUATION_FILE).read_text())
    for e in ev["per_episode"]:
        e["episode_return"] = 999.0
    (trial / EVALUATION_FILE).write_text(json.dumps(ev))


def test_dm14r_tampered_evaluation_is_left_out_of_the_report_and_named(study):
    _tamper_evaluation(_trial(study))
    data = load_study(study)
    bad = next(t for t in data.trials if t.label == "nature_cnn" and t.seed == 0)
    assert not bad.done and "evaluation.json' is changed since it was written (checksum differs)" in bad.reason
    warnings = _warnings(data, metric_stats(data.arms, reps=50, seed=0))
    assert any("nature_cnn seed 0" in w and "checksum differs" in w for w in warnings)
    assert all(e.get("episode_return") != 999.0 for t in data.trials if t.done for e in t.episodes)


def test_dm14e_tampered_evaluation_is_refused_by_export(study, tmp_path):
    _tamper_evaluation(_trial(study))
    with pytest.raises(DamagedTrialError, match=r"export refused: .*evaluation.json' is changed .*checksum"):
        export_study(study, tmp_path / "export", report=False)
    assert not (tmp_path / "export").exists()  # nothing published


def test_dm09r_report_uses_the_trials_not_a_hand_edited_header(study):
    rec = json.loads((study / "study.json").read_text())
    (study / "study.json").write_text(json.dumps({**rec, "steps": 999, "scenario": "highway"}))
    data = load_study(study)
    assert (data.scenario, data.steps) == ("paper", 128)
    mismatch = data.header_mismatches()
    assert len(mismatch) == 2 and "study.json says scenario 'highway'" in mismatch[0]


def test_dm27_unreadable_curves_are_named(study):
    (_trial(study) / PROGRESS_FILE).write_bytes(b"\x00\xff garbage")
    data = load_study(study)
    bad = next(t for t in data.trials if t.label == "nature_cnn" and t.seed == 0)
    assert bad.done and any(PROGRESS_FILE in w for w in bad.warnings)
    assert any("progress.csv is unreadable" in w for w in _warnings(data, metric_stats(data.arms, reps=50, seed=0)))


def test_dm12_config_json_has_a_checksum(study):
    trial = _trial(study)
    assert CONFIG_FILE in json.loads((trial / STATUS_FILE).read_text())["checksums"]
    meta = json.loads((trial / CONFIG_FILE).read_text())
    meta["config"]["ppo"]["learning_rate"] = 0.5  # fingerprint kept: only the checksum can tell
    (trial / CONFIG_FILE).write_text(json.dumps(meta))
    folder = TrialFolder(trial)
    assert folder.config_problem(meta["fingerprint"]) == "changed since it was written (checksum differs)"
    with pytest.raises(DamagedTrialError, match="config.json' is changed.*rewrites config.json"):
        folder.open_finished(model=False)
    folder.write_config(meta)  # a repair writes through the folder: the recorded checksum follows
    assert folder.config_problem(meta["fingerprint"]) is None


def test_x15_evaluate_on_an_export_names_the_source_trial(study, tmp_path):
    dest = tmp_path / "export"
    export_study(study, dest, report=False)
    with pytest.raises(ConfigError) as err:
        evaluate_run(dest / "nature_cnn" / "seed_0")
    msg = _one_line(str(err.value))
    assert "export of" in msg and f"drivefx evaluate {study.resolve()}/nature_cnn/seed_0" in msg
    assert "rerun the train/compare" not in msg


def test_x17_a_second_export_removes_the_other_studys_trial_folders(study, tmp_path):
    dest = tmp_path / "export"
    export_study(study, dest, report=False)
    assert (dest / "sam_msnet" / "seed_0").is_dir()
    other = tmp_path / "other"
    shutil.copytree(study, other)
    rec = json.loads((other / "study.json").read_text())
    rec["arms"] = [a for a in rec["arms"] if a["label"] == "nature_cnn"]
    rec["trials"] = [t for t in rec["trials"] if t["label"] == "nature_cnn"]
    (other / "study.json").write_text(json.dumps(rec))
    export_study(other, dest, report=False)
    assert not (dest / "sam_msnet").exists()
    assert (dest / "nature_cnn" / "seed_1" / EVALUATION_FILE).is_file()
