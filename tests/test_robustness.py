"""Robustness for real: a tiny trained study evaluated on other scenarios and under perturbations.

One tiny study (nature_cnn and a narrow sam_msnet, 2 seeds, 128 steps, 64x64 frames,
10 s episodes, 1 evaluation episode) is trained once per test session (tests/tiny_studies.py, conftest.py); its full
matrix (33 conditions) runs once. The perturbation checks
run on real frames of the paper scenario.
"""

from __future__ import annotations

import csv
import json
import statistics
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from drivefx_core.errors import ConfigError
from drivefx_core.robustness import perturbations as P
from drivefx_core.robustness.conditions import Condition, evaluate_run_under, load_trial
from drivefx_core.robustness.matrix import cell_path, plan_robustness, run_robustness
from drivefx_core.scenarios import make_env
from tests.tiny_studies import EXTRACTORS, N_CONDITIONS, REPS, SEEDS, SETS, STEPS


@pytest.fixture(scope="module")
def study(tiny_robust_study):
    return tiny_robust_study


@pytest.fixture(scope="module")
def matrix(tiny_robust_matrix):
    return tiny_robust_matrix


def _cli():
    from drivefx_core.cli.main import cli

    return cli


def _trial(study: Path, arm: str = "nature_cnn", seed: int = 0) -> Path:
    return study / arm / f"seed_{seed}"


# -- perturbations on real frames ------------------------------------------------------------


def _clean_and_perturbed(name: str, level: int, steps: int = 3, seed: int = 1_000_006):
    """Observations of the same race, unperturbed (no wrapper) and perturbed, same actions."""
    zero = np.zeros(1, dtype=np.float32)
    out = []
    for perturbations in ([], [(name, level)]):
        cfg = P.env_config(perturbations, "paper", {})
        env = P.wrap(make_env("paper", config=cfg or None), perturbations)
        obs = [env.reset(seed=seed)[0]]
        for _ in range(steps):
            obs.append(env.step(zero)[0])
        out.append((env, obs))
    return out


def test_level_zero_is_the_identity_and_draws_are_seeded():
    for name, p in P.PERTURBATIONS.items():
        if p.kind != "observation":
            assert P.env_config([(name, 0)], "paper", {"duration": 10}) == {"duration": 10}
            continue
        (plain, clean), (wrapped, zero) = _clean_and_perturbed(name, 0, steps=2)
        assert not isinstance(plain, P.PerturbedObservation)
        assert isinstance(wrapped, P.PerturbedObservation)  # the wrapper's own level-0 code runs
        for a, b in zip(clean, zero, strict=True):
            np.testing.assert_array_equal(a, b)
    # same seed: the same noise; another seed: other noise
    frames = []
    for seed in (1_000_000, 1_000_000, 1_000_001):
        env = P.wrap(make_env("paper"), [("noise", 2)])
        obs, _ = env.reset(seed=seed)
        clean = env.unwrapped.observe_frame()
        frames.append(obs[-1].astype(int) - clean)
        env.close()
    np.testing.assert_array_equal(frames[0], frames[1])
    assert not np.array_equal(frames[0], frames[2])


def test_noise_and_brightness_change_pixels_as_documented():
    (_, clean), (_, noisy) = _clean_and_perturbed("noise", 2, steps=1)
    x, y = clean[-1].astype(float), noisy[-1].astype(float)
    inside = (x > 64) & (x < 190)  # no clipping at 0 or 255 within 4 std
    diff = (y - x)[inside]
    assert abs(diff.std() - 16.0) < 0.5 and abs(diff.mean()) < 0.3
    (_, clean), (_, bright) = _clean_and_perturbed("brightness", 2, steps=1)
    offset, contrast = P.get_perturbation("brightness").value(2)
    expect = np.clip(np.rint(contrast * (clean[-1].astype(float) - 128) + 128 + offset), 0, 255)
    np.testing.assert_array_equal(bright[-1], expect.astype(np.uint8))


def test_occlusion_blacks_out_exactly_its_patches():
    (_, clean), (_, one) = _clean_and_perturbed("occlusion", 1)
    (_, _), (_, four) = _clean_and_perturbed("occlusion", 3)
    side = P.occluder_side(clean[0].shape)
    assert side == round(0.2 * 150) == 30
    for c, o, f in zip(clean, one, four, strict=True):
        assert not (c == 0).any()  # nothing rendered is grey 0
        assert int((o == 0).sum()) == side * side  # one patch, all of it black
        changed = o != c
        assert changed.sum() <= side * side and (o[changed] == 0).all()
        assert (f[o == 0] == 0).all()  # the levels are nested: level 3 holds level 1's patch
        assert side * side <= int((f == 0).sum()) <= 4 * side * side


def test_delay_returns_the_observation_of_k_steps_ago():
    for level, k in ((1, 1), (2, 2)):
        (_, clean), (_, late) = _clean_and_perturbed("delay", level, steps=5)
        for t, obs in enumerate(late):
            np.testing.assert_array_equal(obs, clean[max(0, t - k)])
        assert not np.array_equal(late[-1], clean[-1])


def test_render_and_traffic_perturbations_change_the_env_config():
    from drivefx_core.scenarios.rendering import EGO_COLOR, OPPONENT_COLOR, grey_level

    w3 = P.get_perturbation("grey_weights").value(3)
    assert w3 == P.STOCK_GREY_WEIGHTS
    assert abs(grey_level(EGO_COLOR, w3) - grey_level(OPPONENT_COLOR, w3)) <= 1  # 177 vs 176
    env = make_env("paper", config=P.env_config([("grey_weights", 3), ("zoom", 2)], "paper", {}))
    obs_cfg = env.unwrapped.config["observation"]
    assert list(obs_cfg["weights"]) == list(w3) and obs_cfg["scaling"] == pytest.approx(2.5 * 0.6)
    env.close()
    cfg = P.env_config([("opponents", 3), ("slow_opponents", 3), ("ego_speed", 2)], "paper", {})
    env = make_env("paper", config=cfg)
    for seed in (1_000_000, 1_000_001):
        env.reset(seed=seed)
        u = env.unwrapped
        assert u.n_opponents == 10
        assert u.vehicle.speed == 14.0
        assert all(3.0 <= v.speed <= 6.0 for v in u.road.vehicles if v is not u.vehicle)
    env.close()
    with pytest.raises(ConfigError, match="defined for scenario"):
        P.env_config([("opponents", 1)], "highway", {})


def test_parse_errors_are_one_line():
    with pytest.raises(ConfigError, match="Did you mean: noise"):
        P.parse_perturb("nois=1")
    with pytest.raises(ConfigError, match="0, 1, 2, 3"):
        P.parse_perturb("noise=4")
    with pytest.raises(ConfigError, match="has no level"):
        P.parse_perturb("noise")


# -- evaluate RUN --scenario / --perturb --------------------------------------------------


def test_intensity_zero_equals_the_plain_evaluation(study):
    trial = _trial(study)
    final = json.loads((trial / "evaluation.json").read_text())
    ev, cond = evaluate_run_under(trial, perturb=[f"{n}=0" for n in P.PERTURBATIONS])
    assert cond.id == "+".join(f"{n}=0" for n in P.PERTURBATIONS)
    assert [e.seed for e in ev.episodes] == final["seeds"]
    assert [e.episode_return for e in ev.episodes] == [e["episode_return"] for e in final["per_episode"]]
    assert [e.steps for e in ev.episodes] == [e["steps"] for e in final["per_episode"]]
    # through the CLI, with an output file
    out = study.parent / "noise0.json"
    res = CliRunner().invoke(_cli(), ["evaluate", str(trial), "--perturb", "noise=0", "--out", str(out)])
    assert res.exit_code == 0, res.output
    rec = json.loads(out.read_text())
    assert rec["condition"] == "noise=0"
    assert [e["episode_return"] for e in rec["per_episode"]] == [e["episode_return"] for e in final["per_episode"]]


def test_evaluate_on_another_scenario_and_perturbed(study):
    trial = _trial(study, "sam_msnet", 1)
    res = CliRunner().invoke(_cli(), ["evaluate", str(trial), "--scenario", "merge", "--perturb", "delay=1",
                                      "--episodes", "1"])
    assert res.exit_code == 0, res.output
    assert "Condition: scenario=merge+delay=1" in res.output


def test_incompatible_scenario_is_refused_before_work_starts(study, tmp_path):
    from conftest import assert_one_line_error, run_cli

    trial = _trial(study)
    proc = run_cli("evaluate", str(trial), "--scenario", "intersection")
    assert_one_line_error(proc, "'intersection' has action space", "(highway, merge)")
    res = CliRunner().invoke(_cli(), ["evaluate", str(trial), "--scenario", "highway", "--perturb", "opponents=2"])
    assert res.exit_code == 2 and "'opponents' is defined for scenario(s) paper only" in res.output
    copy = tmp_path / "copy"
    import shutil

    shutil.copytree(study, copy, ignore=shutil.ignore_patterns("robustness", "report", "checkpoints"))
    t0 = time.perf_counter()
    res = CliRunner().invoke(_cli(), ["robustness", str(copy), "--scenario", "roundabout"])
    assert res.exit_code == 2 and "'roundabout' has action space" in res.output
    assert time.perf_counter() - t0 < 5 and not (copy / "robustness").exists()  # nothing evaluated
    res = CliRunner().invoke(_cli(), ["robustness", str(copy), "--perturb", "glare"])
    assert res.exit_code == 2 and "Unknown perturbation 'glare'" in res.output
    assert not (copy / "robustness").exists()


# -- the matrix ---------------------------------------------------------------------------


def test_matrix_has_every_arm_and_condition(study, matrix):
    plan, rec, _ = matrix
    assert len(plan.conditions) == N_CONDITIONS
    ids = [c["id"] for c in rec["conditions"]]
    assert ids[:3] == ["in_distribution", "scenario=highway", "scenario=merge"]
    assert set(ids[3:]) == {f"{n}={lv}" for n in P.PERTURBATIONS for lv in (1, 2, 3)}
    assert rec["arms"] == EXTRACTORS and rec["episodes"] == 1 and rec["reps"] == REPS
    rows = rec["rows"]
    assert len(rows) == len(EXTRACTORS) * N_CONDITIONS * 2  # x survival, return
    keys = {(r["arm"], r["condition"], r["metric"]) for r in rows}
    assert keys == {(a, c, m) for a in EXTRACTORS for c in ids for m in ("survival_s", "return")}
    with open(plan.out / "matrix.csv") as fh:
        assert len(list(csv.DictReader(fh))) == len(rows)
    # every number from the cell files: per-seed score, IQM (= mean of 2 seeds), paired drop
    for r in rows:
        key = "survival_s" if r["metric"] == "survival_s" else "episode_return"
        per_seed = {}
        for seed in range(SEEDS):
            folder = _trial(study, r["arm"], seed)
            cond = next(c for c in plan.conditions if c.id == r["condition"])
            cell = json.loads(cell_path(plan.out, r["arm"], seed, cond).read_text())
            assert cell["key"]["trial_fingerprint"] == load_trial(folder).fingerprint
            eps = cell["evaluation"]["per_episode"][:1]
            assert [e["seed"] for e in eps] == [1_000_000]
            per_seed[seed] = statistics.fmean(e[key] for e in eps)
        assert r["per_seed"] == {str(s): pytest.approx(v) for s, v in per_seed.items()}
        assert r["seeds"] == SEEDS and r["iqm"] == pytest.approx(statistics.fmean(per_seed.values()))
        assert r["iqm_ci95_low"] <= r["iqm"] <= r["iqm_ci95_high"]
        base = next(b for b in rows if (b["arm"], b["condition"], b["metric"]) ==
                    (r["arm"], "in_distribution", r["metric"]))
        drops = [float(base["per_seed"][s]) - v for s, v in ((str(k), v) for k, v in per_seed.items())]
        assert r["drop_iqm"] == pytest.approx(statistics.fmean(drops), abs=1e-9)
    # the in-distribution cell is the trial's own evaluation (no episode replayed)
    cell = json.loads(cell_path(plan.out, "nature_cnn", 0, Condition()).read_text())
    final = json.loads((_trial(study) / "evaluation.json").read_text())
    assert cell["source"] == "evaluation.json"
    assert cell["evaluation"]["per_episode"] == final["per_episode"][:1]
    # cells share one env per trial where only the observation wrapper differs: same episodes
    # as a fresh env (drivefx evaluate --perturb)
    for cid, perturb in (("delay=2", ["delay=2"]), ("zoom=3", ["zoom=3"])):
        cond = next(c for c in plan.conditions if c.id == cid)
        cell = json.loads(cell_path(plan.out, "sam_msnet", 1, cond).read_text())
        ev, _ = evaluate_run_under(_trial(study, "sam_msnet", 1), perturb=perturb)
        assert [e.episode_return for e in ev.episodes] == \
            [e["episode_return"] for e in cell["evaluation"]["per_episode"]]
    # the 10 s limit caps survival
    assert all(0 < r["iqm"] <= 10 for r in rows if r["metric"] == "survival_s")
    assert rec["run"]["computed"] == len(plan.trials) * N_CONDITIONS


def test_rerun_recomputes_nothing(study, matrix):
    plan, rec, first_seconds = matrix
    cells = sorted((plan.out / "cells").rglob("*.json"))
    assert len(cells) == len(plan.trials) * N_CONDITIONS
    before = {p: p.stat().st_mtime_ns for p in cells}
    t0 = time.perf_counter()
    again = run_robustness(plan_robustness(study), reps=REPS)
    seconds = time.perf_counter() - t0
    assert again["run"]["computed"] == 0 and again["run"]["cached"] == len(cells)
    assert {p: p.stat().st_mtime_ns for p in cells} == before
    assert again["rows"] == rec["rows"] and again["inputs"] == rec["inputs"]
    assert seconds < first_seconds / 3
    # --perturb / --scenario choose a subset, all of it cached already
    sub = plan_robustness(study, perturb=["noise", "delay=2"], scenarios=["highway"])
    assert [c.id for c in sub.conditions] == ["in_distribution", "scenario=highway", "noise=1", "noise=2",
                                              "noise=3", "delay=2"]
    res = run_robustness(sub, reps=REPS, examples=False)
    assert res["run"]["computed"] == 0
    assert len(res["conditions"]) == N_CONDITIONS and res["rows"] == rec["rows"]  # extends, never shrinks
    assert (plan.out / "perturbations.png").is_file()
    with pytest.raises(ConfigError, match="more than the trials' 1 evaluation episodes"):
        plan_robustness(study, episodes=2)


def test_report_has_a_robustness_section_and_compare_opts_in(study, matrix):
    from drivefx_core.report import build_report

    rep = build_report(study, media=False, reps=REPS, latency_reps=1)
    md = (study / "report" / "report.md").read_text()
    assert "## Robustness" in md and "robustness_heatmap.png" in md and "robustness_curves.png" in md
    assert "perturbations.png" in md
    data = json.loads((study / "report" / "report.json").read_text())
    curves = data["robustness"]["figures"]["curves"]
    assert len(curves["axes"]) == len(P.PERTURBATIONS)
    assert all({s["label"] for s in ax["series"]} == set(EXTRACTORS) for ax in curves["axes"])
    assert rep.html.read_text().count("data:image/png") >= 5
    # compare --robustness: the trials are done and every cell is there, so nothing runs
    args = ["compare", *EXTRACTORS, "--steps", str(STEPS), "--seeds", str(SEEDS), "--out", str(study),
            "--no-report", "--no-progress", "--robustness"]
    for s in SETS:
        args += ["--set", s]
    res = CliRunner().invoke(_cli(), args)
    assert res.exit_code == 0, res.output
    assert f"Cells: 0 computed, {2 * SEEDS * N_CONDITIONS} reused" in res.output
    assert "scenario=highway" in res.output


def test_export_carries_the_matrix_and_the_report_rebuilds_it(study, matrix, tmp_path):
    from drivefx_core.export import export_study
    from drivefx_core.report import build_report

    dest = tmp_path / "exported"
    files = {p.relative_to(dest).as_posix() for p in export_study(study, dest, report=False)}
    assert {"robustness/matrix.json", "robustness/matrix.csv", "robustness/perturbations.png"} <= files
    n_cells = sum(1 for f in files if f.startswith("robustness/cells/"))
    assert n_cells == len(list((study / "robustness" / "cells").rglob("*.json"))) > 0
    assert not any(f.endswith(".zip") for f in files)  # never a model
    build_report(dest, media=False, reps=REPS, latency_reps=1)
    md = (dest / "report" / "report.md").read_text()
    assert "## Robustness" in md and "robustness_heatmap.png" in md


def test_another_scenario_keeps_what_the_agent_sees_and_the_backend_only():
    from drivefx_core.config import load_config
    from drivefx_core.robustness.conditions import TrialRun, env_settings

    cfg = load_config(sets=["env.scenario=paper", "env.config.backend=highway", "env.config.duration=12",
                            "env.config.observation.scaling=2.0"])
    trial = TrialRun(folder=Path("unused"), meta={}, config=cfg)
    target, opts = env_settings(trial, Condition(scenario="highway"))
    carried = opts.get("config") or {}
    assert target == "highway"
    assert carried.get("backend") == "highway" and carried["observation"]["scaling"] == 2.0
    assert "duration" not in carried  # scenario-specific: the target's own duration holds
    _, own = env_settings(trial, Condition())
    assert (own.get("config") or {}).get("duration") == 12
