"""Baselines, parallel trials, seed power and the report of committed files, on a tiny real study.

One study (nature_cnn, 2 seeds, 128 steps, 64x64 frames, 8 s episodes) is trained
twice: in this process, one trial after another, and by ``drivefx compare --jobs 2``
(two processes at once). Everything else reads those folders.
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from drivefx_core.baselines import (
    BASELINES_FILE,
    LaneKeeper,
    RandomSteering,
    ensure_baselines,
    paired_improvement,
)
from drivefx_core.config import parse_value
from drivefx_core.study import compare, summarize

SETS = [
    "ppo.n_steps=64",
    "ppo.batch_size=32",
    "ppo.n_epochs=2",
    "eval.episodes=3",
    "eval.freq=64",
    "eval.periodic_episodes=1",
    "env.config.duration=8",
    "env.config.observation.observation_shape=[64, 64]",
    "train.checkpoint_freq=0",
    "train.torch_threads=1",  # the jobs use 1 thread each: same arithmetic, same numbers
    "extractor.features_dim=32",
]
STEPS = 128
SEEDS = (0, 1)


@pytest.fixture(scope="module")
def studies(tmp_path_factory):
    root = tmp_path_factory.mktemp("baselines")
    seq = root / "sequential"
    overrides = {k: parse_value(v) for k, _, v in (s.partition("=") for s in SETS)}
    compare(["nature_cnn"], steps=STEPS, seeds=len(SEEDS), out=seq, overrides=overrides)
    par = root / "jobs2"
    args = [sys.executable, "-m", "drivefx_core.cli.main", "compare", "nature_cnn", "--steps", str(STEPS),
            "--seeds", str(len(SEEDS)), "--out", str(par), "--jobs", "2", "--no-report", "--no-progress",
            *[a for s in SETS for a in ("--set", s)]]
    proc = subprocess.run(args, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return seq, par, proc.stdout


def _episodes(path: Path) -> list[tuple[int, float]]:
    return [(e["steps"], e["episode_return"]) for e in json.loads(path.read_text())["per_episode"]]


def test_jobs_2_gives_the_sequential_results(studies):
    seq, par, stdout = studies
    assert stdout.count("done    nature_cnn seed") == 2
    for s in SEEDS:
        for name in ("evaluation.json", "evaluation_untrained.json"):
            a, b = _episodes(seq / "nature_cnn" / f"seed_{s}" / name), _episodes(par / "nature_cnn" / f"seed_{s}" / name)
            assert [x[0] for x in a] == [x[0] for x in b]
            assert np.allclose([x[1] for x in a], [x[1] for x in b], rtol=1e-6, atol=1e-6)
    # the two seeds learned different things (the comparison above is not vacuous)
    assert _episodes(seq / "nature_cnn/seed_0/evaluation.json") != _episodes(seq / "nature_cnn/seed_1/evaluation.json")
    # and a rerun of the parallel study skips both trials
    again = summarize(par)
    assert [r.seeds_done for r in again.rows] == [2]


def test_baseline_rows_in_summary(studies):
    seq, _, _ = studies
    summary = summarize(seq)
    assert [r.label for r in summary.rows] == ["nature_cnn"]
    assert [(r.label, r.kind, r.seeds_done) for r in summary.baselines] == [
        ("untrained nature_cnn", "baseline", 2), ("random steering", "baseline", 2),
        ("lane keeper (true state)", "baseline", 1)]
    for r in [*summary.rows, *summary.baselines]:
        assert isinstance(r.survival_s_mean, float) and r.survival_s_mean > 0
        assert isinstance(r.return_mean, float)
    # the untrained row is the trials' own step-0 evaluations, also the curve's first point
    un = [json.loads((seq / f"nature_cnn/seed_{s}/evaluation_untrained.json").read_text()) for s in SEEDS]
    assert summary.baselines[0].survival_s_mean == pytest.approx(np.mean([u["mean_survival_s"] for u in un]))
    with open(seq / "nature_cnn/seed_0/eval_curve.csv") as fh:
        curve = list(csv.DictReader(fh))
    assert (curve[0]["kind"], curve[0]["timesteps"]) == ("untrained", "0")
    assert float(curve[0]["mean_return"]) == pytest.approx(un[0]["mean_return"])
    vs = summary.rows[0].vs_untrained
    trained = [json.loads((seq / f"nature_cnn/seed_{s}/evaluation.json").read_text())["mean_survival_s"]
               for s in SEEDS]
    assert vs["n"] == 2
    assert vs["difference"] == pytest.approx(np.mean(trained) - np.mean([u["mean_survival_s"] for u in un]))
    with open(seq / "summary.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["kind"] for r in rows] == ["arm", "baseline", "baseline", "baseline"]
    assert float(rows[0]["survival_vs_untrained_diff_s"]) == pytest.approx(vs["difference"])
    md = (seq / "summary.md").read_text()
    assert "| lane keeper (true state) | 1/1 |" in md and "| random steering | 2/2 |" in md


def test_lane_keeper_beats_random_steering_and_is_cached(studies):
    seq, _, _ = studies
    summary = summarize(seq)
    lane, rand = summary.baselines[2], summary.baselines[1]
    assert lane.survival_s_mean > 2 * rand.survival_s_mean
    cache = seq / BASELINES_FILE
    before = cache.stat().st_mtime_ns, cache.read_text()
    ensure_baselines(seq)  # cached: nothing recomputed or rewritten
    assert (cache.stat().st_mtime_ns, cache.read_text()) == before


def test_baseline_policies_on_the_real_env():
    from drivefx_core.scenarios import make_env

    env = make_env("paper", config={"duration": 4, "observation": {"observation_shape": [64, 64]}})
    try:
        keeper = LaneKeeper(env)
        env.reset(seed=1_000_000)
        action, _ = keeper.predict(None)
        assert action.shape == (1,) and -1 <= float(action[0]) <= 1
        a = [RandomSteering(env.action_space, 3).predict(None)[0] for _ in range(2)]
        b = RandomSteering(env.action_space, 3)
        assert np.array_equal(a[0], b.predict(None)[0])  # one stream per seed: reproducible
    finally:
        env.close()


def test_paired_improvement():
    res = paired_improvement({0: 10.0, 1: 12.0}, {0: 2.0, 1: 4.0, 2: 9.0})
    assert res["n"] == 2 and res["difference"] == pytest.approx(8.0)
    assert res["ratio"] == pytest.approx(11.0 / 3.0) and res["ci95"] == [8.0, 8.0]
    assert paired_improvement({0: 1.0}, {1: 1.0})["difference"] is None


def test_seed_power_on_synthetic_scores():
    from drivefx_core.report.power import pair_power, seed_power

    grid = (2, 3, 5, 10, 20, 30)
    far = pair_power([1.0, 1.2, 0.9, 1.1, 1.0], [5.0, 5.1, 4.9, 5.2, 5.0], grid=grid)
    assert far["seeds_needed"] == {"mean": 2, "iqm": 2}
    same = pair_power([1.0, 2.0, 3.0, 4.0, 5.0], [1.0, 2.0, 3.0, 4.0, 5.0], grid=grid)
    assert same["seeds_needed"] == {"mean": None, "iqm": None}
    assert max(same["power"]["mean"].values()) < 0.5
    close = pair_power([4.0, 6.0, 5.0, 7.0, 3.0], [6.0, 8.0, 7.0, 9.0, 5.0], grid=grid)
    assert 3 <= close["seeds_needed"]["mean"] <= 30  # separable, but not with a handful
    pairs = seed_power({"a": {0: 1.0, 1: 1.1}, "b": {0: 5.0, 1: 5.1}, "c": {0: 3.0}}, grid=grid)
    assert [(p["x"], p["y"]) for p in pairs] == [("a", "b")]  # c has one seed: no estimate
    assert pairs[0]["difference"]["mean"] == pytest.approx(-4.0)


def test_report_rebuilds_from_exported_small_files(studies, tmp_path):
    from drivefx_core.export import export_study
    from drivefx_core.report import build_report

    seq, _, _ = studies
    dest = tmp_path / "results" / "tiny"
    files = export_study(seq, dest)
    names = {f.name for f in files}
    assert {"study.json", "summary.csv", BASELINES_FILE, "evaluation_untrained.json", "eval_curve.csv"} <= names
    assert not list(dest.rglob("*.zip")) and not list(dest.rglob("events.out.*"))
    rep = build_report(dest, reps=200, latency_reps=3)
    assert any("no finished trial has a model.zip" in w for w in rep.warnings)
    base = rep.data["baselines"]
    assert [r["label"] for r in base["rows"]] == ["untrained nature_cnn", "random steering",
                                                  "lane keeper (true state)"]
    assert base["rows"][0]["metrics"]["survival_s"]["n_seeds"] == 2
    assert base["improvement_over_untrained"]["nature_cnn"]["survival_s"]["n"] == 2
    assert "seed_power" in rep.data
    md = (dest / "report" / "report.md").read_text()
    assert "## Baselines" in md and "## Seeds needed to separate each pair" in md
    # an export refuses a folder that holds something else
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "x.txt").write_text("x")
    with pytest.raises(Exception, match="not empty"):
        export_study(seq, tmp_path / "other")
    export_study(seq, dest)  # an earlier export of the same study is updated


def test_export_summarises_the_copied_trials_not_the_studys_stale_summary(studies, tmp_path):
    """A compare writes summary.csv when it ends: exported mid-study, the study's own summary
    holds fewer trials than the copy. The export's summary is computed from the copied trials,
    and the copy, results only, refuses a compare or a robustness run into it."""
    import shutil

    from click.testing import CliRunner

    from drivefx_core.cli.main import cli
    from drivefx_core.export import export_study
    from drivefx_core.study import EXPORT_FILE, is_export

    seq, _, _ = studies
    src = tmp_path / "study"
    shutil.copytree(seq, src)
    # the summary as a compare wrote it when seed 1 had not finished yet
    shutil.move(src / "nature_cnn" / "seed_1", tmp_path / "seed_1")
    summarize(src).write()
    shutil.move(tmp_path / "seed_1", src / "nature_cnn" / "seed_1")
    assert "1/2" in (src / "summary.md").read_text()

    dest = tmp_path / "results" / "tiny"
    export_study(src, dest)
    assert is_export(dest) and not is_export(src)
    assert json.loads((dest / EXPORT_FILE).read_text())["source"] == str(src.resolve())
    fresh, copied = summarize(src), summarize(dest)  # the copy has no models: done on evaluations
    assert [r.seeds_done for r in copied.rows] == [2] and not copied.missing
    assert copied.rows[0].return_mean == fresh.rows[0].return_mean
    assert copied.rows[0].survival_s_ci == fresh.rows[0].survival_s_ci
    assert (dest / "summary.csv").read_text() == copied.to_csv()
    assert "2/2" in (dest / "summary.md").read_text()
    assert not list(dest.rglob("*.zip"))

    for args, words in ((["compare", "nature_cnn", "--steps", str(STEPS), "--seeds", "2", "--out", str(dest),
                          *[a for s in SETS for a in ("--set", s)]], "is an export"),
                        (["robustness", str(dest), "--quick"], "is an export")):
        res = CliRunner().invoke(cli, args)
        assert res.exit_code == 2 and "Traceback" not in res.output, res.output
        lines = [ln for ln in res.stderr.strip().splitlines() if ln.strip()]
        assert len(lines) == 1 and words in lines[0], res.stderr
    assert summarize(dest).to_csv() == copied.to_csv()  # nothing was retrained or moved aside


@pytest.mark.parametrize("args", [["--jobs", "0"], ["--jobs", "two"], ["--jobs", "2", "--executor", "ray"]])
def test_jobs_cli_errors(args, tmp_path):
    from click.testing import CliRunner

    from drivefx_core.cli.main import cli

    res = CliRunner().invoke(cli, ["compare", "nature_cnn", "--out", str(tmp_path / "s"), *args])
    assert res.exit_code == 2 and "Traceback" not in res.output
    lines = [ln for ln in res.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and "--jobs" in lines[0], res.stderr
    assert not (tmp_path / "s").exists()  # refused before anything was planned
