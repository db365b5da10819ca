"""Studies for real: PPO training on highway-env, summaries, resume after SIGKILL, refusals.

Kept small for 2 CPU cores: 64x64 frames, 5 s episodes, a few hundred steps,
small extractors (nature_cnn, a narrow sam_msnet).
"""

from __future__ import annotations

import csv
import json
import os
import re
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

import pytest
from click.testing import CliRunner

from drivefx_core.config import parse_value
from drivefx_core.errors import ConfigError, DrivefxError
from drivefx_core.study import compare, mean_ci, plan_study, summarize, t95, write_study_record
from drivefx_core.trial import is_done

pytestmark = pytest.mark.slow  # trains PPO for real

REPO = Path(__file__).resolve().parents[1]

# tiny but real: every key below is an ordinary --set key
SETS = [
    "ppo.n_steps=64",
    "ppo.n_epochs=2",
    "eval.episodes=2",
    "eval.freq=64",
    "eval.periodic_episodes=1",
    "env.config.duration=5",
    "env.config.observation.observation_shape=[64, 64]",
    "train.checkpoint_freq=64",
    "train.torch_threads=1",
    "extractor.features_dim=32",
    "extractors.sam_msnet.widths=[4, 8, 8]",
    "extractors.sam_msnet.hidden=[32]",
]
STEPS = 192
EXTRACTORS = ["nature_cnn", "sam_msnet"]


def _overrides() -> dict:
    """The same settings as a Python ``overrides`` dict (dotted keys)."""
    return {k: parse_value(v) for k, _, v in (s.partition("=") for s in SETS)}


def _set_args(sets=SETS) -> list[str]:
    return [a for s in sets for a in ("--set", s)]


def _cli():
    from drivefx_core.cli.main import cli

    return cli


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("study") / "two_by_two"
    summary = compare(EXTRACTORS, steps=STEPS, seeds=2, scenario="paper", out=out, overrides=_overrides())
    return out, summary


def _evaluations(out: Path, folder: str) -> list[dict]:
    return [json.loads((out / folder / f"seed_{s}" / "evaluation.json").read_text()) for s in (0, 1)]


def test_summary_has_one_row_per_extractor_matching_trial_evaluations(study):
    out, summary = study
    assert [r.label for r in summary.rows] == EXTRACTORS
    assert summary.missing == []
    with open(out / "summary.csv") as fh:
        csv_rows = {r["extractor"]: r for r in csv.DictReader(fh) if r["kind"] == "arm"}
    assert set(csv_rows) == set(EXTRACTORS)
    md = (out / "summary.md").read_text()
    for row in summary.rows:
        evs = _evaluations(out, row.extractor)
        returns = [e["mean_return"] for e in evs]
        survival = [e["mean_survival_s"] for e in evs]
        assert row.seeds_done == row.seeds_total == 2
        assert row.return_mean == pytest.approx(statistics.fmean(returns))
        assert row.survival_s_mean == pytest.approx(statistics.fmean(survival))
        assert row.crash_rate == pytest.approx(statistics.fmean(e["crash_rate"] for e in evs))
        assert row.off_road_rate == pytest.approx(statistics.fmean(e["off_road_rate"] for e in evs))
        # 2 seeds are too few for an interval (a t-interval would be 12.7 standard errors wide)
        assert row.return_ci is None and row.survival_s_ci is None
        assert "(n=2: too few seeds for an interval)" in md
        c = csv_rows[row.label]
        assert float(c["return_mean"]) == pytest.approx(statistics.fmean(returns))
        assert float(c["survival_s_mean"]) == pytest.approx(statistics.fmean(survival))
        assert c["seeds_done"] == "2" and float(c["train_time_s_mean"]) > 0
        for e in evs:  # survival time is steps / policy frequency, per episode
            for ep in e["per_episode"]:
                assert ep["survival_s"] == pytest.approx(ep["steps"] / e["policy_frequency"])
                assert ep["seed"] >= 1_000_000
        assert f"| {row.label} | 2/2 |" in md
    # re-reading the folder gives the same summary
    assert summarize(out).rows[0].return_mean == summary.rows[0].return_mean


def test_trial_folder_format(study):
    out, _ = study
    study_json = json.loads((out / "study.json").read_text())
    assert [a["label"] for a in study_json["arms"]] == EXTRACTORS and study_json["seeds"] == [0, 1]
    assert len(study_json["trials"]) == 4 and study_json["steps"] == STEPS
    trial = out / "sam_msnet" / "seed_1"
    for name in ("config.json", "versions.json", "command.txt", "status.json", "progress.csv",
                 "eval_curve.csv", "model.zip", "evaluation.json"):
        assert (trial / name).is_file(), name
    assert list(trial.glob("events.out.tfevents.*")), "TensorBoard events"
    assert list((trial / "checkpoints").glob("step_*.zip"))
    cfg = json.loads((trial / "config.json").read_text())
    assert cfg["extractor"] == "sam_msnet" and cfg["seed"] == 1
    assert cfg["extractor_kwargs"] == {"features_dim": 32, "widths": [4, 8, 8], "hidden": [32]}
    assert cfg["config"]["ppo"]["n_steps"] == 64 and cfg["config"]["ppo"]["batch_size"] == 64
    assert cfg["policy_kwargs"]["net_arch"] == {"pi": [64, 64], "vf": [64, 64]}
    assert cfg["seeds"]["train_envs"] == [1000] and cfg["seeds"]["eval"] == [1_000_000, 1_000_001]
    versions = json.loads((trial / "versions.json").read_text())
    for key in ("python", "torch", "stable_baselines3", "highway_env", "gymnasium", "drivefx"):
        assert versions[key], key
    plugins = {p["name"]: p for p in versions["plugins"]}
    assert plugins["sam_msnet"]["distribution"] == "drivefx" and plugins["sam_msnet"]["version"]
    status = json.loads((trial / "status.json").read_text())
    assert status["state"] == "done" and status["error"] is None
    assert status["timesteps"] == STEPS and status["train_seconds"] > 0 and status["finished"]
    with open(trial / "progress.csv") as fh:
        steps = [int(float(r["time/total_timesteps"])) for r in csv.DictReader(fh)]
    assert steps == [64, 128, 192]
    with open(trial / "eval_curve.csv") as fh:
        curve = list(csv.DictReader(fh))
    assert [r["kind"] for r in curve][-1] == "final" and int(curve[-1]["timesteps"]) == STEPS
    assert any(r["kind"] == "periodic" for r in curve)
    final = json.loads((trial / "evaluation.json").read_text())
    assert float(curve[-1]["mean_return"]) == pytest.approx(final["mean_return"])


def test_rerun_skips_finished_trials(study):
    out, first = study
    models = sorted(out.glob("*/seed_*/model.zip"))
    before = {p: (p.stat().st_mtime_ns, (p.parent / "status.json").read_text()) for p in models}
    results = []
    summary = compare(EXTRACTORS, steps=STEPS, seeds=2, scenario="paper", out=out,
                      overrides=_overrides(), on_result=results.append)
    assert len(results) == 4 and all(r.skipped for r in results)
    assert {p: (p.stat().st_mtime_ns, (p.parent / "status.json").read_text()) for p in models} == before
    assert [r.return_mean for r in summary.rows] == [r.return_mean for r in first.rows]


def test_rerun_with_other_settings_is_refused_and_extension_allowed(study):
    out, _ = study
    changed = {**_overrides(), "ppo.learning_rate": 1e-4}
    with pytest.raises(ConfigError, match=r"other settings \(ppo\.learning_rate: 0\.0003 -> 0\.0001\)"):
        compare(EXTRACTORS, steps=STEPS, seeds=2, scenario="paper", out=out, overrides=changed)
    with pytest.raises(ConfigError, match="train.steps"):
        plan_study(EXTRACTORS, steps=STEPS * 2, seeds=2, scenario="paper", out=out, overrides=_overrides())
    # same settings, one more seed and one more extractor: allowed, only the new trials are pending
    plan = plan_study([*EXTRACTORS, "impala_cnn"], steps=STEPS, seeds=3, scenario="paper", out=out,
                      overrides=_overrides())
    pending = sorted((s.label, s.seed) for s in plan.pending)
    assert pending == [("impala_cnn", 0), ("impala_cnn", 1), ("impala_cnn", 2),
                       ("nature_cnn", 2), ("sam_msnet", 2)]


def test_a_trial_with_another_fingerprint_in_a_matching_study_is_refused(study, tmp_path):
    """study.json matches, but one trial folder holds other settings: refused, nothing touched."""
    import shutil

    out, _ = study
    copy = tmp_path / "study"
    shutil.copytree(out, copy)
    odd = copy / "sam_msnet" / "seed_1"
    cfg = json.loads((odd / "config.json").read_text())
    cfg["fingerprint"] = "0" * len(cfg["fingerprint"])
    cfg["settings"]["config"]["ppo"]["learning_rate"] = 0.01
    (odd / "config.json").write_text(json.dumps(cfg))
    before = {p: p.stat().st_mtime_ns for p in copy.rglob("*") if p.is_file()}
    needle = "already holds a trial with other settings (config.ppo.learning_rate: 0.01 -> 0.0003)"
    with pytest.raises(ConfigError, match=re.escape(needle)) as err:
        compare(EXTRACTORS, steps=STEPS, seeds=2, scenario="paper", out=copy, overrides=_overrides())
    assert str(odd) in str(err.value)
    line = _refused(["compare", *EXTRACTORS, "--steps", str(STEPS), "--seeds", "2", "--scenario", "paper",
                     "--out", str(copy), "--no-progress", *_set_args()], needle)
    assert "sam_msnet/seed_1" in line
    assert {p: p.stat().st_mtime_ns for p in copy.rglob("*") if p.is_file()} == before


def test_evaluate_command_reproduces_the_final_evaluation(study, tmp_path):
    out, _ = study
    trial = out / "nature_cnn" / "seed_0"
    target = tmp_path / "ev.json"
    res = CliRunner().invoke(_cli(), ["evaluate", str(trial), "--episodes", "2", "--out", str(target)])
    assert res.exit_code == 0, res.output
    assert "mean return" in res.output
    again = json.loads(target.read_text())
    final = json.loads((trial / "evaluation.json").read_text())
    assert again["seeds"] == final["seeds"] == [1_000_000, 1_000_001]
    assert again["mean_return"] == pytest.approx(final["mean_return"])
    assert again["mean_survival_s"] == pytest.approx(final["mean_survival_s"])


def test_train_command_and_resume_through_the_cli(tmp_path):
    run = tmp_path / "run"
    args = ["train", "nature_cnn", "--steps", "100", "--seed", "3", "--out", str(run), *_set_args()]
    res = CliRunner().invoke(_cli(), args)
    assert res.exit_code == 0, res.output
    assert "becomes 128 steps" in res.output  # whole rollouts, said out loud
    status = json.loads((run / "status.json").read_text())
    assert status["state"] == "done" and status["timesteps"] == 128
    assert json.loads((run / "config.json").read_text())["seeds"]["train_envs"] == [3000]
    mtime = (run / "model.zip").stat().st_mtime_ns
    res = CliRunner().invoke(_cli(), args)
    assert res.exit_code == 0 and "already done" in res.output
    assert (run / "model.zip").stat().st_mtime_ns == mtime
    res = CliRunner().invoke(_cli(), [*args, "--set", "ppo.gamma=0.9"])
    assert res.exit_code == 2 and "other settings (config.ppo.gamma: 0.99 -> 0.9)" in res.stderr
    # same seed, same settings, another folder: the same trained policy and the same races
    twin = tmp_path / "twin"
    res = CliRunner().invoke(_cli(), [str(twin) if a == str(run) else a for a in args])
    assert res.exit_code == 0, res.output
    a, b = (json.loads((d / "evaluation.json").read_text()) for d in (run, twin))
    assert a["per_episode"] == b["per_episode"]


def test_sigkill_mid_trial_then_rerun_completes(tmp_path):
    out = tmp_path / "killed"
    sets = [s for s in SETS if not s.startswith(("ppo.n_steps", "train.checkpoint_freq", "eval.freq"))]
    sets += ["ppo.n_steps=32", "train.checkpoint_freq=32", "eval.freq=0"]
    cmd = [sys.executable, "-m", "drivefx_core.cli.main", "compare", "nature_cnn", "sam_msnet",
           "--steps", "480", "--seeds", "1", "--out", str(out), "--no-progress", *_set_args(sets)]
    env = {**os.environ, "DRIVEFX_NO_PROGRESS": "1"}
    first, second = out / "nature_cnn" / "seed_0", out / "sam_msnet" / "seed_0"
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, cwd=tmp_path)
    try:
        deadline = time.time() + 180
        while time.time() < deadline and proc.poll() is None:
            if is_done(first) and list((second / "checkpoints").glob("step_*.zip")):
                break
            time.sleep(0.05)
        assert proc.poll() is None, proc.stdout.read().decode()
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert not is_done(second)
    killed_status = json.loads((second / "status.json").read_text())
    assert killed_status["state"] == "running"  # SIGKILL: nobody could record anything
    model_mtime = (first / "model.zip").stat().st_mtime_ns
    first_status = (first / "status.json").read_text()

    rerun = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300)
    assert rerun.returncode == 0, rerun.stdout + rerun.stderr
    assert "skipped (done before)" in rerun.stdout and "resumed from step" in rerun.stdout
    assert (first / "model.zip").stat().st_mtime_ns == model_mtime
    assert (first / "status.json").read_text() == first_status
    status = json.loads((second / "status.json").read_text())
    assert status["state"] == "done" and status["attempts"] == 2
    assert status["resumed_from"] >= 32 and status["timesteps"] == 480
    # and the step-0 network's records of its first attempt (a resume measures neither again)
    assert status["signal"] == killed_status["signal"] and status["signal"]["passed"] is True
    assert status["untrained_eval_seconds"] == killed_status["untrained_eval_seconds"]
    with open(second / "progress.csv") as fh:
        steps = [int(float(r["time/total_timesteps"])) for r in csv.DictReader(fh)]
    assert steps == list(range(32, 481, 32))  # logs stitched: no gap, no duplicate
    with open(out / "summary.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["extractor"] for r in rows if r["kind"] == "arm"] == ["nature_cnn", "sam_msnet"]
    assert all(r["seeds_done"] == "1" and r["return_ci95_low"] == "n/a" for r in rows)
    # the resumed trial keeps the untrained evaluation of its first attempt (step 0 of its curve)
    assert "untrained sam_msnet" in [r["extractor"] for r in rows]
    with open(second / "eval_curve.csv") as fh:
        assert [r["kind"] for r in csv.DictReader(fh)] == ["untrained", "final"]
    assert not (out / "study.lock").exists()


# -- refusals: one line, exit status 2, nothing trained ----------------------------


def _refused(args, *needles, env=None):
    res = CliRunner(env=env).invoke(_cli(), args)
    assert res.exit_code == 2, (res.exit_code, res.output)
    assert "Traceback" not in res.output
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, res.stderr
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


def _unwritable(tmp_path: Path) -> Path:
    if os.geteuid() == 0:  # root writes anywhere chmod allows: use a read-only filesystem
        return Path("/sys/drivefx-test/out")
    d = tmp_path / "ro"
    d.mkdir()
    d.chmod(0o500)
    return d / "out"


@pytest.mark.parametrize(
    "extra, needles",
    [
        (["nature_cnn", "--scenario", "papr"], ["Unknown scenario 'papr'", "Did you mean: paper"]),
        (["nature_cnn", "natur_cnn"], ["unknown extractor 'natur_cnn'", "Did you mean: nature_cnn"]),
        (["nature_cnn", "--steps", "0"], ["--steps must be a positive integer"]),
        (["nature_cnn", "--steps", "-5"], ["--steps must be a positive integer"]),
        (["nature_cnn", "--steps", "lots"], ["--steps must be a positive integer, got 'lots'"]),
        (["nature_cnn", "--seeds", "0"], ["--seeds must be a positive integer"]),
        (["nature_cnn", "--set", "ppo.learnin_rate=1e-4"], ["Did you mean: learning_rate"]),
        (["nature_cnn", "--set", "ppo.n_steps=abc"], ["ppo.n_steps must be an integer"]),
        (["nature_cnn", "--set", "ppo.gamma=2"], ["ppo.gamma must be in (0, 1]"]),
        (["nature_cnn", "--set", "ppo.verbose=1"], ["ppo.verbose cannot be set"]),
        (["nature_cnn", "--set", "extractor.widths=[4]"], ["extractor 'nature_cnn' has no option 'widths'"]),
        (["sam_msnet", "--set", "extractors.sam_msnet.widht=[4]"], ["Did you mean: widths"]),
        (["nature_cnn", "--set", "env.config.durration=5"], ["durration", "Did you mean: duration"]),
        (["nature_cnn", "--config", "missing.toml"], ["config file 'missing.toml' does not exist"]),
    ],
)
def test_compare_refuses_bad_input_before_training(tmp_path, extra, needles):
    out = tmp_path / "never"
    _refused(["compare", *extra, "--out", str(out), "--steps", "64"] if "--steps" not in extra
             else ["compare", *extra, "--out", str(out)], *needles)
    assert not out.exists()


def test_compare_refuses_bad_output_paths(tmp_path):
    f = tmp_path / "a_file"
    f.write_text("x")
    _refused(["compare", "nature_cnn", "--steps", "64", "--out", str(f)], "is a file")
    _refused(["compare", "nature_cnn", "--steps", "64", "--out", str(f / "sub")], "is a file")
    _refused(["compare", "nature_cnn", "--steps", "64", "--out", str(_unwritable(tmp_path))], "not writable")
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("not a study")
    _refused(["compare", "nature_cnn", "--steps", "64", "--out", str(foreign)], "not empty")
    _refused(["train", "nature_cnn", "--steps", "64", "--out", str(foreign)], "not empty")
    assert sorted(p.name for p in foreign.iterdir()) == ["notes.txt"]


def test_pretrained_without_weights_is_refused(tmp_path):
    env = {"DRIVEFX_WEIGHTS_DIR": str(tmp_path / "w"), "TORCH_HOME": str(tmp_path / "torch")}
    line = _refused(["compare", "squeezenet1_1", "--pretrained", "--steps", "64", "--out",
                     str(tmp_path / "s")], "no imagenet weights for 'squeezenet1_1'", env=env)
    assert "never downloads" in line


def test_pretrained_plan_uses_local_weights_and_keeps_sam_msnet_from_scratch(tmp_path, monkeypatch):
    import torch
    import torchvision

    wdir = tmp_path / "w"
    wdir.mkdir()
    torch.save(torchvision.models.squeezenet1_1().state_dict(), wdir / "squeezenet1_1.pth")
    monkeypatch.setenv("DRIVEFX_WEIGHTS_DIR", str(wdir))
    plan = plan_study(["sam_msnet", "squeezenet1_1"], pretrained=True, steps=64, seeds=1,
                      out=tmp_path / "s", overrides=_overrides())
    assert [a.label for a in plan.arms] == ["sam_msnet", "squeezenet1_1 (pretrained)"]
    assert [a.folder for a in plan.arms] == ["sam_msnet", "squeezenet1_1-pretrained"]
    assert any("sam_msnet has no pretrained weights" in n for n in plan.notices)
    kwargs = {s.extractor: dict(s.extractor_kwargs) for s in plan.specs}
    assert kwargs["squeezenet1_1"].get("pretrained") is True and "pretrained" not in kwargs["sam_msnet"]


def test_train_and_evaluate_refusals(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    _refused(["train", "natur_cnn", "--out", str(tmp_path / "r")], "Did you mean: nature_cnn")
    _refused(["train", "nature_cnn", "--seed", "5000", "--out", str(tmp_path / "r")], "[0, 999]")
    _refused(["train", "nature_cnn", "--steps", "0", "--out", str(tmp_path / "r")], "--steps")
    _refused(["train", "nature_cnn", "--steps", "64", "--out", str(f)], "is a file")
    _refused(["evaluate", str(tmp_path / "nope")], "is not a folder")
    (tmp_path / "empty").mkdir()
    _refused(["evaluate", str(tmp_path / "empty")], "no readable config.json")
    _refused(["evaluate", str(tmp_path / "empty"), "--episodes", "0"], "--episodes must be a positive integer")
    assert not (tmp_path / "r").exists()


def test_another_live_process_holds_the_study(tmp_path):
    out = tmp_path / "locked"
    write_study_record(plan_study(["nature_cnn"], steps=64, seeds=1, out=out, overrides=_overrides()))
    # a drivefx process holding the study's lock (as a running compare does); a live Python
    # that is not drivefx does not lock it (tests/test_reliability_inputs.py)
    hold = ("import sys, time; from pathlib import Path; from drivefx_core.study import study_lock\n"
            "with study_lock(Path(sys.argv[1])):\n    print('held', flush=True); time.sleep(60)")
    sleeper = subprocess.Popen([sys.executable, "-c", hold, str(out)], stdout=subprocess.PIPE, text=True)
    try:
        assert sleeper.stdout.readline().strip() == "held"
        with pytest.raises(DrivefxError, match=f"another drivefx process \\(pid {sleeper.pid}\\)"):
            plan_study(["nature_cnn"], steps=64, seeds=1, out=out, overrides=_overrides())
    finally:
        sleeper.kill()
        sleeper.wait()
    plan_study(["nature_cnn"], steps=64, seeds=1, out=out, overrides=_overrides())  # stale lock: fine


def test_installed_script_refuses_in_one_line(tmp_path):
    from conftest import assert_one_line_error, run_cli

    proc = run_cli("compare", "nature_cnn", "--steps", "0", "--out", str(tmp_path / "x"))
    assert_one_line_error(proc, "--steps must be a positive integer")
    proc = run_cli("compare", "resnet81", "--steps", "64", "--out", str(tmp_path / "x"))
    assert_one_line_error(proc, "Did you mean: resnet18")


def test_mean_ci():
    assert mean_ci([1.0]) == (1.0, None)
    m, ci = mean_ci([1.0, 2.0, 3.0])
    assert m == 2.0 and ci == pytest.approx((2.0 - 4.303 / 3**0.5, 2.0 + 4.303 / 3**0.5), abs=1e-3)
    assert t95(1) == pytest.approx(12.706, abs=1e-3) and t95(200) == pytest.approx(1.972, abs=1e-3)
