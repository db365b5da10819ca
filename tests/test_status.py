"""``drivefx status STUDY``: each planned trial's state, read from its folder, and who runs the study.

The finished study is the session's shared tiny one (tests/conftest.py); the states of an
unfinished study are made in a copy through the trial folder's own writer. Real stops
(SIGTERM, SIGKILL) and what status says of them are in tests/test_reliability_signals.py.
"""

from __future__ import annotations

import json
import os
import shutil

from drivefx_core.provenance import now_iso
from drivefx_core.study.progress import study_progress
from drivefx_core.study.resume import study_lock
from drivefx_core.trialfolder import EVALUATION_FILE, MODEL_FILE, RUNNING, TrialFolder
from tests.conftest import assert_one_line_error, run_cli


def test_a_finished_study_lists_every_trial_done_with_its_survival(tiny_robust_study):
    proc = run_cli("status", str(tiny_robust_study))
    assert proc.returncode == 0, proc.stderr
    record = json.loads((tiny_robust_study / "study.json").read_text())
    lines = proc.stdout.splitlines()
    assert lines[0].endswith(f"{len(record['trials'])} trials ({len(record['trials'])} done); not running")
    for t in record["trials"]:
        ev = json.loads((tiny_robust_study / t["folder"] / EVALUATION_FILE).read_text())
        row = next(ln for ln in lines if ln.split()[:3] == [t["label"], str(t["seed"]), "done"])
        assert f"survival {ev['mean_survival_s']:.2f} s" in row, row
    assert "rerun" not in proc.stdout  # nothing to go on with


def _train_seconds(folder: TrialFolder) -> float:
    return folder.read_status()["train_seconds"]


def test_an_unfinished_study_says_what_is_interrupted_running_and_to_run(tiny_robust_study, tmp_path):
    study = tmp_path / "study"
    shutil.copytree(tiny_robust_study, study)
    record = json.loads((study / "study.json").read_text())
    folders = {(t["label"], t["seed"]): TrialFolder(study / t["folder"]) for t in record["trials"]}
    killed, never = folders["nature_cnn", 0], folders["sam_msnet", 0]
    # killed while training in the run's own process: status.json still says running
    status = killed.read_status()
    status.update(state=RUNNING, phase="training")
    killed.write_status(status)
    killed.file(EVALUATION_FILE).unlink()
    killed.file(MODEL_FILE).unlink(missing_ok=True)
    shutil.rmtree(never.path)  # planned, never started
    prog = study_progress(study)
    states = {(t.label, t.seed): t.state for t in prog.trials}
    assert prog.runner_pid is None
    assert states == {("nature_cnn", 0): "interrupted", ("nature_cnn", 1): "done",
                      ("sam_msnet", 0): "to run", ("sam_msnet", 1): "done"}
    # what is left, at the pace of each arm's finished trial, less what the checkpoint holds
    steps = [int(p.stem.split("_")[1]) for p in killed.checkpoint_dir.glob("step_*.zip")]
    held = max(steps, default=0) / status["target_steps"]
    want = _train_seconds(folders["nature_cnn", 1]) * (1 - held) + _train_seconds(folders["sam_msnet", 1])
    assert abs(prog.remaining_seconds() - want) < 1e-6
    proc = run_cli("status", str(study))
    assert proc.returncode == 0, proc.stderr
    assert "(2 done, 1 interrupted, 1 to run); not running" in proc.stdout.splitlines()[0]
    row = next(ln for ln in proc.stdout.splitlines() if ln.split()[:3] == ["nature_cnn", "0", "interrupted"])
    assert (f"resumes from step {max(steps):,}" if steps else "restarts from step 0") in row, row
    assert f"About {want / 3600:,.1f} h of training left" in proc.stdout
    # made by the Python API, the study records no compare command line: status names the folder
    assert f"To go on, rerun the study's compare (drivefx compare ... --out {study})" in proc.stdout
    # while a drivefx run holds the study's lock, a trial it (re)started is running; one that still
    # says running from an earlier run, which this run has not reached again, is interrupted
    with study_lock(study):
        for started, state in ((now_iso(), "running"), ("2026-01-01T00:00:00+00:00", "interrupted")):
            killed.write_status({**status, "started": started})
            prog = study_progress(study)
            assert prog.runner_pid == os.getpid()
            assert [t.state for t in prog.trials if (t.label, t.seed) == ("nature_cnn", 0)] == [state], started
            assert prog.count("to run") == 1
    summary = json.loads(run_cli("status", str(study), "--json").stdout)
    assert summary["counts"] == {"done": 2, "running": 0, "interrupted": 1, "failed": 0, "to run": 1,
                                 "damaged": 0}


def test_a_folder_that_is_no_study_is_one_line(tiny_robust_study, tmp_path):
    assert_one_line_error(run_cli("status", str(tmp_path)), str(tmp_path), "not a study folder", "--out")
    assert_one_line_error(run_cli("status", ""), "STUDY is empty")
    trial = tiny_robust_study / "nature_cnn" / "seed_0"
    assert_one_line_error(run_cli("status", str(trial)), "is a trial folder (drivefx train)", "status.json")
