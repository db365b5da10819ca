"""Damage each file of a finished study in turn; the rerun repairs it and loses nothing.

One real study (nature_cnn x 3 seeds, a few hundred steps at 64x64) is trained
once. Each test copies it, damages one file of seed 0, 1 and 2 (truncated, random
bytes, deleted), reruns the same ``drivefx compare`` and checks what it says and
what is on disk: a result that was intact is unchanged, a repair says which it
was (rebuilt, re-evaluated or retrained) in one line, the damaged file is kept
in ``damaged/``, and the study never has to be thrown away.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import pytest
from click.testing import CliRunner


def sha256_file(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


SETS = [
    "ppo.n_steps=64",
    "ppo.n_epochs=1",
    "eval.episodes=1",
    "eval.freq=64",
    "eval.periodic_episodes=1",
    "env.config.duration=5",
    "env.config.observation.observation_shape=[64, 64]",
    "train.checkpoint_freq=64",
    "train.torch_threads=1",
    "extractor.features_dim=32",
]
STEPS = 128
SEEDS = (0, 1, 2)
MODES = ("truncated", "garbage", "deleted")  # seed 0, 1, 2


def _compare(out: Path):
    from drivefx_core.cli.main import cli

    args = ["compare", "nature_cnn", "--steps", str(STEPS), "--seeds", str(len(SEEDS)),
            "--out", str(out), "--no-report", "--no-progress"]
    return CliRunner().invoke(cli, args + [a for s in SETS for a in ("--set", s)])


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    out = tmp_path_factory.mktemp("damage") / "study"
    res = _compare(out)
    assert res.exit_code == 0, res.output
    return out


def _trial(out: Path, seed: int) -> Path:
    return out / "nature_cnn" / f"seed_{seed}"


def _damage(path: Path, mode: str) -> None:
    if mode == "deleted":
        shutil.rmtree(path) if path.is_dir() else path.unlink()
        return
    data = path.read_bytes()
    if mode == "truncated":
        path.write_bytes(data[: len(data) // 2])
    else:
        path.write_bytes(os.urandom(max(64, len(data))))


def _evaluation(trial: Path) -> dict:
    ev = json.loads((trial / "evaluation.json").read_text())
    return {k: ev[k] for k in ("mean_return", "mean_survival_s", "crash_rate", "per_episode")}


def _rerun_with(finished: Path, tmp_path: Path, name: str):
    """Copy the study, damage ``name`` in seed k with MODES[k], rerun; (out, before, result)."""
    out = tmp_path / "study"
    shutil.copytree(finished, out)
    before = {s: _evaluation(_trial(out, s)) for s in SEEDS}
    sums = {s: sha256_file(_trial(out, s) / "model.zip") for s in SEEDS}
    for seed, mode in zip(SEEDS, MODES, strict=True):
        _damage(_trial(out, seed) / name, mode)
    res = _compare(out)
    assert res.exit_code == 0, res.output
    assert "Traceback" not in res.output
    for s in SEEDS:  # every trial done again, with a readable result
        st = json.loads((_trial(out, s) / "status.json").read_text())
        assert st["state"] == "done" and _evaluation(_trial(out, s)), (s, st)
    return out, before, sums, res.output


def _lines(output: str, needle: str) -> list[str]:
    return [ln for ln in output.splitlines() if needle in ln]


def test_damaged_evaluation_is_re_evaluated_from_the_model(finished, tmp_path):
    out, before, sums, output = _rerun_with(finished, tmp_path, "evaluation.json")
    for s in SEEDS:
        assert _evaluation(_trial(out, s)) == before[s]  # the same model on the same seeds
        assert sha256_file(_trial(out, s) / "model.zip") == sums[s]  # nothing retrained
    lines = _lines(output, "re-evaluated from model.zip")
    assert len(lines) == 3 and all("done" in ln for ln in lines), output
    assert "Repair: nature_cnn seed 0: evaluation.json is" in output
    assert len(list((_trial(out, 0) / "damaged").glob("evaluation.json.*"))) == 1  # kept


def test_damaged_model_is_retrained_from_its_checkpoint(finished, tmp_path):
    out, before, sums, output = _rerun_with(finished, tmp_path, "model.zip")
    lines = _lines(output, "retrained (model.zip is")
    assert len(lines) == 3 and all("from checkpoint step 64" in ln for ln in lines), output
    for s in SEEDS:
        st = json.loads((_trial(out, s) / "status.json").read_text())
        assert st["state"] == "done" and st["resumed_from"] == 64 and st["timesteps"] == STEPS
        # the result it replaced is kept next to it
        assert list((_trial(out, s) / "damaged").glob("evaluation.json.*"))
    assert list((_trial(out, 0) / "damaged").glob("model.zip.*"))  # the truncated model too


def test_damaged_status_is_rebuilt_and_nothing_is_retrained(finished, tmp_path):
    out, before, sums, output = _rerun_with(finished, tmp_path, "status.json")
    for s in SEEDS:
        assert _evaluation(_trial(out, s)) == before[s]
        assert sha256_file(_trial(out, s) / "model.zip") == sums[s]
        st = json.loads((_trial(out, s) / "status.json").read_text())
        assert st["state"] == "done" and st["timesteps"] == STEPS and st["train_seconds"] > 0
    assert len(_lines(output, "rebuilt it from evaluation.json (nothing retrained)")) == 3, output


def test_damaged_trial_config_is_rewritten(finished, tmp_path):
    out, before, sums, output = _rerun_with(finished, tmp_path, "config.json")
    for s in SEEDS:
        assert _evaluation(_trial(out, s)) == before[s]
        cfg = json.loads((_trial(out, s) / "config.json").read_text())
        assert cfg["seed"] == s and cfg["extractor"] == "nature_cnn"
    assert len(_lines(output, "config.json was")) == 3, output


@pytest.mark.parametrize("mode", MODES)
def test_damaged_study_record_is_rebuilt_from_the_trials(finished, tmp_path, mode):
    out = tmp_path / "study"
    shutil.copytree(finished, out)
    _damage(out / "study.json", mode)
    res = _compare(out)
    assert res.exit_code == 0, res.output
    why = "missing" if mode == "deleted" else "unreadable"
    assert f"Repair: study.json is {why}: rebuilt from the 3 trial folder(s)" in res.output
    assert "3 done already, 0 to run" in res.output
    study = json.loads((out / "study.json").read_text())
    assert [t["seed"] for t in study["trials"]] == list(SEEDS)
    assert "| nature_cnn | 3/3 |" in (out / "summary.md").read_text()


def test_a_study_record_that_cannot_be_rebuilt_is_explained_in_one_line(finished, tmp_path):
    out = tmp_path / "study"
    shutil.copytree(finished, out)
    _damage(out / "study.json", "garbage")
    from drivefx_core.cli.main import cli

    args = ["compare", "nature_cnn", "--steps", str(STEPS), "--seeds", "3", "--out", str(out),
            "--no-report", *[a for s in SETS for a in ("--set", s)], "--set", "ppo.gamma=0.9"]
    res = CliRunner().invoke(cli, args)
    assert res.exit_code == 2
    assert "study.json' is unreadable and trial nature_cnn/seed_0 was made with other settings" \
        in res.output and "ppo.gamma" in res.output, res.output


def test_damaged_eval_curve_gets_its_final_row_back(finished, tmp_path):
    out, before, sums, output = _rerun_with(finished, tmp_path, "eval_curve.csv")
    for s in SEEDS:
        rows = (_trial(out, s) / "eval_curve.csv").read_text().splitlines()
        assert rows[0].startswith("timesteps,kind") and rows[-1].startswith(f"{STEPS},final,")
    assert len(_lines(output, "eval_curve.csv was")) == 3, output


@pytest.mark.parametrize("name", ["progress.csv", "checkpoints"])
def test_damaged_logs_and_checkpoints_of_a_finished_trial_change_nothing(finished, tmp_path, name):
    """Neither is part of a result: the trials stay done and nothing is retrained."""
    out = tmp_path / "study"
    shutil.copytree(finished, out)
    if name == "checkpoints":
        ckpts = sorted((_trial(out, 0) / "checkpoints").glob("*.zip"))
        _damage(ckpts[0], "truncated")
        _damage(sorted((_trial(out, 1) / "checkpoints").glob("*.zip"))[0], "garbage")
        _damage(_trial(out, 2) / "checkpoints", "deleted")
    else:
        for seed, mode in zip(SEEDS, MODES, strict=True):
            _damage(_trial(out, seed) / name, mode)
    res = _compare(out)
    assert res.exit_code == 0, res.output
    assert "3 done already, 0 to run" in res.output
    assert len(_lines(res.output, "skipped (done before)")) == 3, res.output


def test_summary_intervals_use_the_reports_method_and_need_three_seeds(finished, tmp_path):
    """One interval method (the report's stratified bootstrap), never outside the seeds' values."""
    from drivefx_core.report.stats import aggregate
    from drivefx_core.study import summarize

    row = summarize(finished).rows[0]
    survival = {s: _evaluation(_trial(finished, s))["mean_survival_s"] for s in SEEDS}
    lo, hi = row.survival_s_ci
    assert min(survival.values()) - 1e-9 <= lo <= row.survival_s_mean <= hi <= max(survival.values()) + 1e-9
    assert (lo, hi) == pytest.approx(aggregate({"x": survival})["x"].estimates["mean"].ci)
    # two seeds: said plainly, not a t-interval 12.7 standard errors wide
    out = tmp_path / "study"
    shutil.copytree(finished, out)
    shutil.rmtree(_trial(out, 2))
    summary = summarize(out)
    assert summary.rows[0].seeds_done == 2 and summary.rows[0].survival_s_ci is None
    summary.write()
    md = (out / "summary.md").read_text()
    assert "(n=2: too few seeds for an interval)" in md and "t-interval" not in md


def test_a_resume_redoes_the_periodic_evaluation_the_stop_skipped(finished, tmp_path):
    """Stopped after the checkpoint at step 64 was written, before the evaluation at 64."""
    out = tmp_path / "study"
    shutil.copytree(finished, out)
    trial = _trial(out, 0)
    st = json.loads((trial / "status.json").read_text())
    st.update(state="running", phase="training", trained=False, timesteps=64)
    (trial / "status.json").write_text(json.dumps(st))
    for name in ("model.zip", "evaluation.json"):
        (trial / name).unlink()
    rows = (trial / "eval_curve.csv").read_text().splitlines()
    (trial / "eval_curve.csv").write_text("\n".join(rows[:1]) + "\n")  # no evaluation yet
    res = _compare(out)
    assert res.exit_code == 0, res.output
    assert "resumed from step 64" in res.output
    kinds = [ln.split(",")[:2] for ln in (trial / "eval_curve.csv").read_text().splitlines()[1:]]
    assert kinds == [["64", "periodic"], [str(STEPS), "final"]]


def test_a_trial_killed_while_evaluating_is_re_evaluated_and_never_called_trained(finished, tmp_path):
    """Killed (SIGKILL, OOM) after training, during the final evaluation: the rerun evaluates
    the final model again and says so; it does not train, and its line does not say "trained"."""
    out = tmp_path / "study"
    shutil.copytree(finished, out)
    trial = _trial(out, 0)
    before, model = _evaluation(trial), sha256_file(trial / "model.zip")
    st = json.loads((trial / "status.json").read_text())
    st.update(state="running", phase="evaluating", trained=True, timesteps=STEPS)
    (trial / "status.json").write_text(json.dumps(st))
    (trial / "evaluation.json").unlink()
    rows = (trial / "eval_curve.csv").read_text().splitlines()
    (trial / "eval_curve.csv").write_text("\n".join(r for r in rows if ",final," not in r) + "\n")
    res = _compare(out)
    assert res.exit_code == 0, res.output
    [line] = _lines(res.output, "nature_cnn seed 0:")
    assert line.strip().startswith("done") and "re-evaluated from model.zip" in line, line
    assert "[trained]" not in line and "resumed from" not in line, line
    assert _evaluation(trial) == before and sha256_file(trial / "model.zip") == model  # not retrained
    st = json.loads((trial / "status.json").read_text())
    assert st["state"] == "done" and st["timesteps"] == STEPS
    assert st["train_seconds"] > 0  # the training time of the run that trained it, kept


# -- more damage, found by trying (each crashed with a traceback or failed a trial before)

def _unfinish(trial: Path) -> None:
    """Make ``trial`` one that was stopped at its step-64 checkpoint."""
    st = json.loads((trial / "status.json").read_text())
    st.update(state="interrupted", phase="training", trained=False, timesteps=64)
    (trial / "status.json").write_text(json.dumps(st))
    for name in ("model.zip", "evaluation.json"):
        (trial / name).unlink()


def _edit_json(path: Path, **changes) -> None:
    record = json.loads(path.read_text())
    record.update(changes)
    path.write_text(json.dumps(record))


def _replace_with_file(path: Path) -> None:
    shutil.rmtree(path)
    path.write_text("x")


def _replace_with_folder(path: Path) -> None:
    path.unlink()
    path.mkdir()


def _unfinished_with(fn):
    def damage(out: Path) -> None:
        _unfinish(_trial(out, 0))
        fn(_trial(out, 0))
    return damage


MORE_DAMAGE = {
    "status.json fields of the wrong type": (
        lambda out: _edit_json(_trial(out, 0) / "status.json", checksums=[1], attempts="x", timesteps="abc"),
        0, "status.json is not a status record (checksums is list [1]); this run will rebuild"),
    "study.json fields of the wrong type": (
        lambda out: _edit_json(out / "study.json", arms=5, trials="x"),
        0, "Repair: study.json is unreadable: rebuilt from the 3 trial folder(s)"),
    "baselines.json not a table": (
        lambda out: (out / "baselines.json").write_text("[1, 2]"), 0, "3 done already, 0 to run"),
    "an arm folder replaced by a file": (
        lambda out: _replace_with_file(out / "nature_cnn"),
        2, "nature_cnn' is a file, where the folder of trial"),
    "summary.csv replaced by a folder": (
        lambda out: _replace_with_folder(out / "summary.csv"),
        2, "a file or folder is in the way of one drivefx writes; move it away and rerun"),
    "checkpoints of an unfinished trial replaced by a file": (
        _unfinished_with(lambda t: _replace_with_file(t / "checkpoints")),
        0, "nature_cnn seed 0: return"),
    "evaluation_untrained.json garbage": (  # silently dropped from the summary before
        lambda out: (_trial(out, 0) / "evaluation_untrained.json").write_text('{"per_episode": "zz"}'),
        0, "evaluation_untrained.json is not an evaluation record (fields missing); the trial stays done"),
    "status.json of an unfinished trial with fields of the wrong type": (
        _unfinished_with(lambda t: _edit_json(t / "status.json", attempts="x", checksums="y")),
        0, "resumed from step 64"),
}


@pytest.mark.parametrize("case", list(MORE_DAMAGE))
def test_more_damage_is_repaired_or_one_line(finished, tmp_path, case):
    damage, code, needle = MORE_DAMAGE[case]
    out = tmp_path / "study"
    shutil.copytree(finished, out)
    before = {s: _evaluation(_trial(out, s)) for s in (1, 2)}
    damage(out)
    res = _compare(out)
    assert "Traceback" not in res.output and res.exit_code == code, (res.exit_code, res.output, res.exception)
    assert needle in res.output, res.output
    if code == 2:
        lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith("Error: "), res.stderr
    else:
        for s in SEEDS:
            st = json.loads((_trial(out, s) / "status.json").read_text())
            assert st["state"] == "done", (s, st)
    for s in (1, 2):  # finished trials untouched by the damage are kept as they were
        if (out / "nature_cnn").is_dir():
            assert _evaluation(_trial(out, s)) == before[s]
    if case.startswith("checkpoints"):  # the file that was in the way is kept, not deleted
        assert list((_trial(out, 0) / "damaged").glob("checkpoints.*"))


@pytest.mark.parametrize("mode", MODES)
def test_evaluate_refuses_a_damaged_model_in_one_line(finished, tmp_path, mode):
    from drivefx_core.cli.main import cli

    out = tmp_path / "study"
    shutil.copytree(finished, out)
    _damage(_trial(out, 0) / "model.zip", mode)
    res = CliRunner().invoke(cli, ["evaluate", str(_trial(out, 0)), "--episodes", "1"])
    assert res.exit_code == 2 and "Traceback" not in res.output, (res.exit_code, res.output, res.exception)
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("Error: ") and "model.zip" in lines[0], lines
    assert "rerun" in lines[0] and ("train/compare" in lines[0]), lines[0]
    assert "did not finish" not in lines[0]  # it had finished: the rerun repairs, it does not resume
    assert "retrains the model from the trial's newest checkpoint" in lines[0], lines[0]
