"""Reports for real: a tiny real study (2 extractors x 2 seeds), every figure rendered from it.

Same tiny settings as tests/test_study.py (64x64 frames, 5 s episodes, 192 steps, a
narrow sam_msnet so its SpatialAttention maps exist). Numbers are recomputed here
from the trial files and compared with report.json and the HTML.
"""

from __future__ import annotations

import json
import re
import shutil
import statistics
import warnings
from pathlib import Path

import numpy as np
import pytest
import scipy.stats
from click.testing import CliRunner
from PIL import Image

from drivefx_core.study import compare
from drivefx_core.trialfolder import sha256_file
from tests.test_study import EXTRACTORS, STEPS, _overrides, _set_args

pytestmark = pytest.mark.slow  # trains PPO for real

# the tiny-but-real settings of the study tests
SEEDS = (0, 1)


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("report") / "study"
    compare(EXTRACTORS, steps=STEPS, seeds=len(SEEDS), scenario="paper", out=out, overrides=_overrides())
    return out


@pytest.fixture(scope="module")
def report(study):
    from drivefx_core.report import build_report
    from drivefx_core.report.media import record_media

    record_media(study)  # what compare does before its report: the report itself replays nothing
    rep = build_report(study)
    return rep, json.loads((study / "report" / "report.json").read_text())


def _copy_study(study: Path, dest: Path) -> Path:
    shutil.copytree(study, dest, ignore=shutil.ignore_patterns("report", "checkpoints", "events.out.*"))
    return dest


def _evaluation(study: Path, arm: str, seed: int) -> dict:
    return json.loads((study / arm / f"seed_{seed}" / "evaluation.json").read_text())


# -- files ------------------------------------------------------------------------------------


def test_every_figure_is_a_real_image(report, study):
    rep, rec = report
    folder = study / "report"
    assert rep.out == folder and rep.html == folder / "index.html"
    pngs = ["learning_curves.png", "scores.png", "attention_sam_msnet.png"]
    for name in pngs:
        with Image.open(folder / name) as im:
            im.verify()
        with Image.open(folder / name) as im:
            assert im.format == "PNG" and im.width >= 300 and im.height >= 200, (name, im.size)
            px = np.asarray(im.convert("L"))
            assert px.std() > 5, f"{name} looks blank"
    import imageio.v3 as iio

    for arm in EXTRACTORS:
        frames = iio.imread(folder / f"episode_{arm}.gif", index=None)
        meta = rec["media"][arm]["gif"]
        assert frames.shape[0] > 1 and frames.shape[0] == meta["frames"] <= 60
        assert frames.shape[1] >= 150 and frames.shape[2] >= 150
        assert frames.std() > 5  # a real rendering, not the blank dummy-driver frames
        # one frame per step of the replayed evaluation episode (episodes are short here)
        assert meta["frames"] == rec["media"][arm]["steps"]
    assert rec["media"]["sam_msnet"]["gif"]["size_px"][0] == 2 * 150  # observation | attention
    assert rec["media"]["nature_cnn"]["gif"]["size_px"][0] == 150
    assert {p.name for p in rep.files} >= {*pngs, "episode_nature_cnn.gif", "episode_sam_msnet.gif",
                                           "index.html", "report.md", "report.json"}


def test_html_is_self_contained(report, study):
    html = (study / "report" / "index.html").read_text()
    srcs = re.findall(r'<img src="([^"]+)"', html)
    assert len(srcs) == 6  # 4 PNG figures (learning curves, scores, diagnostics, attention) + 2 GIFs
    assert all(s.startswith(("data:image/png;base64,", "data:image/gif;base64,")) for s in srcs)
    assert "http://" not in html and "https://" not in html and "<script" not in html
    md = (study / "report" / "report.md").read_text()
    for name in ("learning_curves.png", "scores.png", "diagnostics.png", "attention_sam_msnet.png",
                 "episode_sam_msnet.gif"):
        assert f"]({name})" in md


# -- figures: one series per arm ------------------------------------------------------------------


def test_learning_curves_have_one_line_and_band_per_arm(report, study):
    from drivefx_core.report.data import load_study
    from drivefx_core.report.figures import learning_curves_figure

    data = load_study(study)
    fig, _ = learning_curves_figure(data.arms, reps=200)  # the Axes themselves, before saving
    train_ax, eval_ax = fig.axes[:2]
    for ax in (train_ax, eval_ax):
        lines = [ln for ln in ax.get_lines() if (ln.get_gid() or "").startswith("line:")]
        assert sorted(ln.get_gid() for ln in lines) == [f"line:{a}" for a in EXTRACTORS]
        bands = [c.get_gid() for c in ax.collections if (c.get_gid() or "").startswith("band:")]
        assert sorted(bands) == [f"band:{a}" for a in EXTRACTORS]
        assert ax.get_xlabel() == "environment steps"
    # the mean line is the mean over seeds of progress.csv's rollout/ep_rew_mean, interpolated
    line = next(ln for ln in train_ax.get_lines() if ln.get_gid() == "line:nature_cnn")
    curves = []
    for s in SEEDS:
        import csv

        with open(study / "nature_cnn" / f"seed_{s}" / "progress.csv") as fh:
            rows = [r for r in csv.DictReader(fh) if r["rollout/ep_rew_mean"]]
        curves.append(([float(r["time/total_timesteps"]) for r in rows],
                       [float(r["rollout/ep_rew_mean"]) for r in rows]))
    x = np.asarray(line.get_xdata())
    want = np.mean([np.interp(x, cx, cy) for cx, cy in curves], axis=0)
    assert np.allclose(line.get_ydata(), want)
    assert x[0] == max(c[0][0] for c in curves) and x[-1] == min(c[0][-1] for c in curves)
    # what report.json says about the saved figure agrees
    _, rec = report
    meta = rec["figures"]["learning_curves"]
    for ax in meta["axes"]:
        assert [s["arm"] for s in ax["series"]] == EXTRACTORS
        assert sorted(c["arm"] for c in ax["collections"] if c["kind"] == "band") == EXTRACTORS


def test_scores_figure_has_one_point_per_seed_per_arm(report):
    _, rec = report
    meta = rec["figures"]["scores"]
    assert len(meta["axes"]) == 2
    for ax in meta["axes"]:
        points = {c["arm"]: c["points"] for c in ax["collections"] if c["kind"] == "points"}
        assert points == {a: len(SEEDS) for a in EXTRACTORS}
    assert "survival" in meta["axes"][0]["ylabel"]


def test_attention_maps_come_from_every_sam_block_of_the_trained_model(report, study):
    _, rec = report
    sam = rec["media"]["sam_msnet"]
    # 2 branches (3x3, 7x7) x 3 blocks, each with a SpatialAttention module
    assert len(sam["sam_layers"]) == 6 and all(n.endswith(".sam") for n in sam["sam_layers"])
    meta = rec["figures"]["attention:sam_msnet"]
    assert meta["frames"] == 3 and meta["file"] == "attention_sam_msnet.png"
    shapes = sorted({tuple(v) for v in meta["map_shapes"].values()})
    assert shapes == [(16, 16), (32, 32), (64, 64)]  # halved by each block's 2x2 max-pool
    assert rec["media"]["nature_cnn"]["sam_layers"] == []
    assert "attention" not in rec["media"]["nature_cnn"]
    assert not (study / "report" / "attention_nature_cnn.png").exists()
    # the replayed race is the trial's own evaluation episode: same length and return
    for arm in EXTRACTORS:
        m = rec["media"][arm]
        assert m["model_seed"] == 0 and m["episode_seed"] == 1_000_000
        ep = _evaluation(study, arm, 0)["per_episode"][0]
        assert m["steps"] == ep["steps"] and m["return"] == pytest.approx(ep["episode_return"])
        assert m["matches_evaluation"] is True


# -- numbers ------------------------------------------------------------------------------------


def test_report_numbers_equal_the_trial_files(report, study):
    from drivefx_core.report.stats import rliable_modules

    _, rec = report
    library, metrics = rliable_modules()
    html = (study / "report" / "index.html").read_text()
    for metric, key in (("return", "episode_return"), ("survival_s", "survival_s")):
        for arm in EXTRACTORS:
            per_seed = {s: statistics.fmean(e[key] for e in _evaluation(study, arm, s)["per_episode"])
                        for s in SEEDS}
            got = rec["metrics"][metric]["arms"][arm]
            assert got["n_seeds"] == len(SEEDS)
            assert {int(k): v for k, v in got["per_seed"].items()} == pytest.approx(per_seed)
            vals = np.array([per_seed[s] for s in SEEDS])
            assert got["mean"]["value"] == pytest.approx(vals.mean())
            assert got["median"]["value"] == pytest.approx(np.median(vals))
            assert got["iqm"]["value"] == pytest.approx(scipy.stats.trim_mean(vals, 0.25))
            # the CIs are rliable's stratified bootstrap, reproducible from its seed
            ci = _rliable_intervals(library, {arm: vals.reshape(-1, 1)},
                                    lambda x: np.array([metrics.aggregate_mean(x)]),
                                    rec["statistics"]["reps"])
            assert got["mean"]["ci95"] == pytest.approx([ci[arm][0][0], ci[arm][1][0]])
            for stat in ("mean", "median", "iqm"):
                lo, hi = got[stat]["ci95"]
                assert vals.min() - 1e-9 <= lo <= got[stat]["value"] <= hi <= vals.max() + 1e-9
            if metric == "return":
                assert f"{got['mean']['value']:.2f} [{got['mean']['ci95'][0]:.2f}, " in html
        # probability of improvement: Mann-Whitney over seed pairs, ties 1/2
        a = [rec["metrics"][metric]["arms"][EXTRACTORS[0]]["per_seed"][str(s)] for s in SEEDS]
        b = [rec["metrics"][metric]["arms"][EXTRACTORS[1]]["per_seed"][str(s)] for s in SEEDS]
        want = statistics.fmean(1.0 if x > y else 0.5 if x == y else 0.0 for x in a for y in b)
        poi = {(p["x"], p["y"]): p for p in rec["metrics"][metric]["probability_of_improvement"]}
        assert poi[tuple(EXTRACTORS)]["p_x_better"] == pytest.approx(want)
        assert poi[tuple(reversed(EXTRACTORS))]["p_x_better"] == pytest.approx(1 - want)
    # per-trial table and study facts from the trial files
    trials = {(t["label"], t["seed"]): t for t in rec["trials"]}
    for arm in EXTRACTORS:
        for s in SEEDS:
            ev = _evaluation(study, arm, s)
            t = trials[(arm, s)]
            assert t["state"] == "done" and t["episodes"] == ev["episodes"] == 2
            assert t["mean_return"] == pytest.approx(ev["mean_return"])
            assert t["crash_rate"] == pytest.approx(ev["crash_rate"])
    assert rec["scenario"] == "paper" and rec["steps"] == STEPS and rec["seeds"] == list(SEEDS)
    assert rec["evaluation"]["seeds"] == [1_000_000, 1_000_001]
    versions = json.loads((study / "sam_msnet" / "seed_0" / "versions.json").read_text())
    assert rec["versions"]["torch"] == [versions["torch"]]
    assert rec["versions"]["stable_baselines3"] == [versions["stable_baselines3"]]
    assert rec["missing"] == []


def test_bootstrap_intervals_equal_rliables_own_functions(study):
    """The fast in-bootstrap statistics give exactly rliable's intervals (same resamples)."""
    from drivefx_core.report.data import load_study
    from drivefx_core.report.stats import (
        aggregate,
        per_seed_scores,
        probability_of_improvement,
        rliable_modules,
    )

    library, metrics = rliable_modules()
    scores = {a.label: per_seed_scores(a)["survival_s"] for a in load_study(study).arms}
    reps = 300
    agg = aggregate(scores, reps=reps)
    pois = {(p.x, p.y): p for p in probability_of_improvement(scores, reps=reps)}
    x, y = (np.array([scores[a][s] for s in SEEDS]).reshape(-1, 1) for a in EXTRACTORS)
    ci = _rliable_intervals(library, {"x": x}, lambda v: np.array([metrics.aggregate_iqm(v)]), reps)
    pci = _rliable_intervals(library, {"p": [x, y]}, metrics.probability_of_improvement, reps)
    assert agg[EXTRACTORS[0]].estimates["iqm"].ci == pytest.approx((ci["x"][0][0], ci["x"][1][0]))
    assert pois[tuple(EXTRACTORS)].ci == pytest.approx(tuple(np.ravel(pci["p"])))
    assert pois[tuple(EXTRACTORS)].value == pytest.approx(metrics.probability_of_improvement(x, y))


def test_cost_is_measured_on_the_studys_observation_space(report):
    import gymnasium as gym

    from drivefx_core.extractor import build_extractor
    from drivefx_core.introspect import count_parameters, flops_per_observation

    _, rec = report
    space = gym.spaces.Box(0, 255, (1, 64, 64), np.uint8)
    for arm in EXTRACTORS:
        c = rec["cost"][arm]
        kwargs = json.loads(json.dumps(c["extractor_kwargs"]))
        ext = build_extractor(arm, space, **kwargs)
        assert c["obs_shape"] == [1, 64, 64]
        assert c["params"] == count_parameters(ext)[0]
        assert c["flops"] == flops_per_observation(ext, (1, 64, 64))
        assert c["latency_ms"] > 0 and c["latency_reps"] >= 3
    assert rec["cost"]["sam_msnet"]["extractor_kwargs"]["widths"] == [4, 8, 8]


def test_warns_about_fewer_than_three_seeds(report, study):
    _, rec = report
    assert any(w.startswith("Fewer than 3 seeds") for w in rec["warnings"])
    assert "Fewer than 3 seeds" in (study / "report" / "index.html").read_text()
    assert 'class="warn"' in (study / "report" / "index.html").read_text()


def test_overlapping_intervals_are_warned(report):
    from drivefx_core.report.stats import ArmStats, Estimate, ci_overlaps

    a = ArmStats("a", 3, {}, {"iqm": Estimate(1.0, (0.5, 1.5))})
    b = ArmStats("b", 3, {}, {"iqm": Estimate(1.2, (1.4, 2.0))})
    c = ArmStats("c", 3, {}, {"iqm": Estimate(5.0, (4.0, 6.0))})
    assert ci_overlaps({"a": a, "b": b, "c": c}, "iqm") == [("a", "b")]
    _, rec = report
    overlapping = rec["metrics"]["return"]["ci_overlaps"]["iqm"]
    warned = any("confidence intervals of the episode return overlap" in w for w in rec["warnings"])
    assert warned == bool(overlapping)


# -- failed and missing trials ------------------------------------------------------------------------


def test_failed_and_missing_trials_are_named_and_left_out(study, tmp_path):
    from drivefx_core.report import build_report

    s = _copy_study(study, tmp_path / "broken")
    (s / "nature_cnn" / "seed_1" / "evaluation.json").unlink()
    shutil.rmtree(s / "nature_cnn" / "seed_0")
    status_path = s / "sam_msnet" / "seed_0" / "status.json"
    status = json.loads(status_path.read_text())
    status.update(state="failed", error="RuntimeError: boom in the trial")
    status_path.write_text(json.dumps(status))

    from drivefx_core.report.media import record_media

    record_media(s)
    rep = build_report(s, reps=200)
    rec = json.loads((s / "report" / "report.json").read_text())
    missing = {(m["label"], m["seed"]): m for m in rec["missing"]}
    assert set(missing) == {("nature_cnn", 0), ("nature_cnn", 1), ("sam_msnet", 0)}
    assert missing[("sam_msnet", 0)]["state"] == "failed"
    assert missing[("sam_msnet", 0)]["reason"] == "RuntimeError: boom in the trial"
    assert missing[("nature_cnn", 1)]["state"] == "incomplete"
    assert "evaluation.json" in missing[("nature_cnn", 1)]["reason"]
    assert missing[("nature_cnn", 0)]["state"] == "missing"
    assert "does not exist" in missing[("nature_cnn", 0)]["reason"]
    # only sam_msnet seed 1 is left: its numbers, no interval from one seed
    sam = rec["metrics"]["return"]["arms"]["sam_msnet"]
    assert list(sam["per_seed"]) == ["1"] and sam["mean"]["ci95"] is None
    assert sam["mean"]["value"] == pytest.approx(_evaluation(study, "sam_msnet", 1)["mean_return"])
    assert rec["metrics"]["return"]["arms"]["nature_cnn"]["n_seeds"] == 0
    # media from the surviving trial; none for an arm without a finished trial
    assert rec["media"]["sam_msnet"]["model_seed"] == 1
    assert "error" in rec["media"]["nature_cnn"]
    text = " ".join(rep.warnings)
    assert "3 trial(s) failed or missing" in text and "boom in the trial" in text
    assert "No finished seed at all for: nature_cnn" in text
    html = (s / "report" / "index.html").read_text()
    for needle in ("nature_cnn seed 0", "nature_cnn seed 1", "sam_msnet seed 0", "boom in the trial"):
        assert needle in html, needle
    lc = rec["figures"]["learning_curves"]
    assert [x["arm"] for x in lc["axes"][0]["series"]] == ["sam_msnet"]
    assert lc["no_data"]["training"] == ["nature_cnn"]
    assert Image.open(s / "report" / "scores.png").size[0] >= 300


# -- command line ------------------------------------------------------------------------------------


def test_report_command_via_the_installed_script(study, tmp_path):
    from conftest import assert_one_line_error, run_cli

    out = tmp_path / "rep"
    proc = run_cli("report", str(study), "--out", str(out), "--no-media", "--reps", "200")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert f"Report: {out / 'index.html'}" in proc.stdout
    assert "Warning: Fewer than 3 seeds" in proc.stdout
    rec = json.loads((out / "report.json").read_text())
    assert rec["media"] == "skipped (--no-media)" and rec["statistics"]["reps"] == 200
    assert not list(out.glob("*.gif")) and (out / "learning_curves.png").is_file()

    assert_one_line_error(run_cli("report", str(tmp_path / "nope")), "does not exist")


@pytest.mark.parametrize("args, needle", [
    (["{tmp}/empty"], "is not a study folder (study.json missing)"),
    (["{study}/sam_msnet/seed_0"], "is a trial folder, not a study"),
    (["{study}/study.json"], "is not a folder"),
    (["{study}", "--reps", "0"], "--reps must be a positive integer"),
    (["{study}", "--reps", "many"], "--reps must be a positive integer, got 'many'"),
    (["{study}", "--out", "{study}/study.json"], "is a file, not a folder"),
])
def test_report_refuses_bad_input_in_one_line(study, tmp_path, args, needle):
    from drivefx_core.cli.main import cli

    (tmp_path / "empty").mkdir()
    args = [a.format(tmp=tmp_path, study=study) for a in args]
    res = CliRunner().invoke(cli, ["report", *args])
    assert res.exit_code == 2, res.output
    assert "Traceback" not in res.output
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and needle in lines[0], res.stderr


def test_compare_writes_the_report_unless_told_not_to(study, tmp_path, monkeypatch):
    from drivefx_core.cli.main import cli

    base = ["compare", *EXTRACTORS, "--steps", str(STEPS), "--seeds", "2", "--scenario", "paper",
            "--no-progress", *_set_args()]
    s1 = _copy_study(study, tmp_path / "s1")
    res = CliRunner().invoke(cli, [*base, "--out", str(s1), "--no-report"])
    assert res.exit_code == 0, res.output
    assert "skipped (done before)" in res.output and not (s1 / "report").exists()

    # a report that fails only warns: the compare still succeeds
    import drivefx_core.report.build as build

    def broken(*_a, **_k):
        raise RuntimeError("figure backend exploded")

    monkeypatch.setattr(build, "build_report", broken)
    res = CliRunner().invoke(cli, [*base, "--out", str(s1)])
    assert res.exit_code == 0, res.output
    assert "Warning: the report could not be written (RuntimeError: figure backend exploded)" in res.stderr
    monkeypatch.undo()

    res = CliRunner().invoke(cli, [*base, "--out", str(s1)])
    assert res.exit_code == 0, res.output
    assert f"Report: {s1 / 'report' / 'index.html'}" in res.output
    rec = json.loads((s1 / "report" / "report.json").read_text())
    assert [a["label"] for a in rec["arms"]] == EXTRACTORS and rec["missing"] == []


def test_pretrained_arms_are_dashed_in_their_extractors_colour(study):
    import dataclasses

    from drivefx_core.report.data import load_study
    from drivefx_core.report.figures import learning_curves_figure

    arms = load_study(study).arms
    pre = dataclasses.replace(arms[0], label="nature_cnn (pretrained)", pretrained=True)
    fig, meta = learning_curves_figure([*arms, pre], reps=100)
    lines = {ln.get_gid(): ln for ln in fig.axes[0].get_lines() if ln.get_gid()}
    assert set(lines) == {"line:nature_cnn", "line:sam_msnet", "line:nature_cnn (pretrained)"}
    assert lines["line:nature_cnn (pretrained)"].get_linestyle() == "--"
    assert lines["line:nature_cnn"].get_linestyle() == "-"
    assert lines["line:nature_cnn (pretrained)"].get_color() == lines["line:nature_cnn"].get_color()
    assert lines["line:sam_msnet"].get_color() != lines["line:nature_cnn"].get_color()
    assert [s["arm"] for s in meta["axes"][0]["series"]] == [a.label for a in [*arms, pre]]


def test_long_episodes_keep_a_bounded_evenly_spaced_set_of_frames():
    from drivefx_core.report.animation import Episode, frame_indices

    ep = Episode(seed=1_000_000, policy_frequency=5.0)
    for step in range(1500):  # a full 300 s race at 5 Hz
        ep.keep(step, np.full((4, 4), step % 256, np.uint8), {}, max_kept=120)
        ep.rewards.append(1.0)
    assert 60 <= len(ep.frames) <= 120 and ep.frame_steps[0] == 0
    assert len(set(np.diff(ep.frame_steps))) == 1  # evenly spaced
    assert ep.steps == 1500 and ep.survival_s == 300.0
    idx = frame_indices(len(ep.frames), 60)
    assert len(idx) == 60 and idx[0] == 0 and idx[-1] == len(ep.frames) - 1


# -- mean, median and IQM on enough seeds to tell them apart ---------------------------------------

# per-seed scores with a long right tail: mean, median and IQM are three different numbers
SKEWED = {
    "survival_s": {"nature_cnn": [1.0, 1.25, 1.5, 1.75, 2.5, 9.0, 30.0],
                   "sam_msnet": [0.5, 4.0, 4.25, 4.5, 4.75, 6.0, 6.5]},
    "return": {"nature_cnn": [-1.0, 0.0, 0.5, 0.75, 1.0, 2.0, 12.0],
               "sam_msnet": [-6.0, 1.5, 1.75, 2.0, 2.25, 3.5, 3.75]},
}


def _rliable_intervals(library, scores, func, reps):
    """rliable's own bootstrap, seeded as the report seeds it.

    rliable draws its resamples from numpy's global generator (``np.random.choice``),
    whatever ``random_state`` says: the report seeds that one (stats._interval_estimates).
    """
    np.random.seed(0)
    with warnings.catch_warnings():  # arch's random_state deprecation notice
        warnings.simplefilter("ignore", FutureWarning)
        return library.get_interval_estimates(scores, func, reps=reps,
                                              random_state=np.random.RandomState(0))[1]


def _hand_iqm(values) -> float:
    """The 25% trimmed mean by hand: drop int(n/4) values at each end of the sorted list."""
    v = sorted(values)
    cut = len(v) // 4
    return statistics.fmean(v[cut:len(v) - cut])


@pytest.mark.parametrize("n", [5, 7, 8])
def test_aggregates_on_skewed_seeds_equal_rliable_and_numpy(n):
    """aggregate() alone: >= 5 seeds, so mean, median and IQM differ and a swap is caught."""
    from drivefx_core.report.stats import aggregate, rliable_modules

    library, metrics = rliable_modules()
    values = [0.5, 1.0, 1.25, 1.5, 2.0, 6.0, 20.0, 55.0][-n:]
    scores = {"arm": {seed: v for seed, v in zip(range(100, 100 + n), reversed(values), strict=True)}}
    est = aggregate(scores, reps=300)["arm"].estimates
    x = np.array(sorted(values)).reshape(-1, 1)
    want = {"mean": float(np.mean(values)), "median": float(np.median(values)), "iqm": _hand_iqm(values)}
    assert len({round(v, 9) for v in want.values()}) == 3  # the data tells the statistics apart
    assert want["iqm"] == pytest.approx(metrics.aggregate_iqm(x)) == pytest.approx(
        scipy.stats.trim_mean(values, 0.25))
    assert want["mean"] == pytest.approx(metrics.aggregate_mean(x))
    for stat, value in want.items():
        assert est[stat].value == pytest.approx(value, rel=1e-12), stat
    # each interval is rliable's bootstrap of that very statistic (same resamples, seed 0)
    funcs = {"mean": metrics.aggregate_mean, "median": np.median, "iqm": metrics.aggregate_iqm}
    arr = np.array([scores["arm"][s] for s in sorted(scores["arm"])]).reshape(-1, 1)
    for stat, fn in funcs.items():
        ci = _rliable_intervals(library, {"arm": arr}, lambda v, fn=fn: np.array([float(fn(v))]), 300)
        assert est[stat].ci == pytest.approx((ci["arm"][0][0], ci["arm"][1][0])), stat
    cis = {k: est[k].ci for k in want}
    assert len({tuple(np.round(c, 9)) for c in cis.values()}) == 3
    # reproducible: the same scores give the same intervals, whatever numpy's global state
    np.random.seed(12345)
    again = aggregate(scores, reps=300)["arm"].estimates
    assert {k: again[k].ci for k in want} == cis


def test_report_shows_mean_median_and_iqm_of_seven_skewed_seeds(study, tmp_path):
    """The whole report path (trial files -> report.json, report.md) with 7 seeds per arm."""
    s = _copy_study(study, tmp_path / "seven")
    record = json.loads((s / "study.json").read_text())
    n = len(SKEWED["return"]["nature_cnn"])
    trials = []
    for arm in EXTRACTORS:
        template = next(t for t in record["trials"] if t["label"] == arm)
        for seed in range(n):
            folder = s / arm / f"seed_{seed}"
            if not folder.exists():
                shutil.copytree(s / arm / "seed_1", folder)
            ev = json.loads((folder / "evaluation.json").read_text())
            for ep in ev["per_episode"]:  # every episode of the seed scores the seed's value
                ep["episode_return"] = SKEWED["return"][arm][seed]
                ep["survival_s"] = SKEWED["survival_s"][arm][seed]
            (folder / "evaluation.json").write_text(json.dumps(ev))
            # written as a trial writes it: its checksum recorded (else the report refuses it, DM14r)
            status = json.loads((folder / "status.json").read_text())
            status["checksums"]["evaluation.json"] = sha256_file(folder / "evaluation.json")
            (folder / "status.json").write_text(json.dumps(status))
            trials.append({**template, "seed": seed, "folder": f"{arm}/seed_{seed}"})
    record.update(trials=trials, seeds=list(range(n)))
    (s / "study.json").write_text(json.dumps(record))

    build_report = __import__("drivefx_core.report", fromlist=["build_report"]).build_report
    build_report(s, media=False, reps=200, latency_reps=3)
    rec = json.loads((s / "report" / "report.json").read_text())
    md = (s / "report" / "report.md").read_text().splitlines()
    for metric, title in (("return", "Evaluation return"), ("survival_s", "Survival time (s)")):
        rows = md[next(i for i, ln in enumerate(md) if ln.endswith(title)):]
        for arm in EXTRACTORS:
            values = SKEWED[metric][arm]
            want = {"mean": statistics.fmean(values), "median": statistics.median(values),
                    "iqm": _hand_iqm(values)}
            assert len({round(v, 9) for v in want.values()}) == 3
            got = rec["metrics"][metric]["arms"][arm]
            assert got["n_seeds"] == n
            assert [got["per_seed"][str(k)] for k in range(n)] == pytest.approx(values)
            for stat, value in want.items():
                assert got[stat]["value"] == pytest.approx(value), (metric, arm, stat)
            # the table's columns are mean, median, IQM in that order
            row = next(ln for ln in rows if ln.startswith(f"| {arm} |"))
            cells = [c.strip() for c in row.strip("|").split("|")]
            assert cells[1] == f"{n}/{n}"
            assert [c.split(" [")[0] for c in cells[2:5]] == [f"{want[k]:.2f}" for k in
                                                               ("mean", "median", "iqm")]
    # P(nature_cnn > sam_msnet) over the 7 x 7 seed pairs, ties 1/2
    a, b = SKEWED["survival_s"]["nature_cnn"], SKEWED["survival_s"]["sam_msnet"]
    want = statistics.fmean(1.0 if x > y else 0.5 if x == y else 0.0 for x in a for y in b)
    poi = {(p["x"], p["y"]): p for p in rec["metrics"]["survival_s"]["probability_of_improvement"]}
    assert poi[tuple(EXTRACTORS)]["p_x_better"] == pytest.approx(want)
    assert not any(w.startswith("Fewer than 3 seeds") for w in rec["warnings"])


def test_learning_diagnostics_come_from_the_trials_files(report, study):
    """Each arm's signal at step 0 (status.json), diagnostics.csv and progress.csv, nothing recomputed."""
    _, rec = report
    diag = rec["diagnostics"]
    assert diag["recorded"] is True and diag["figure"] == "diagnostics.png"
    for arm in diag["arms"]:
        assert arm["signal"]["recorded"] == len(arm["seeds"]) and arm["signal"]["passed"] is True
        assert arm["values"]["grad_ratio_first"]["first"] > 0
        assert arm["values"]["train/approx_kl"]["end"] is not None
        assert "curves" not in arm  # drawn in the figure, not copied into report.json
    md = (study / "report" / "report.md").read_text()
    assert "## Learning diagnostics" in md and "first layer grad/weight" in md
