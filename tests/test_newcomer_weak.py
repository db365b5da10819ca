"""WEAK cases of the newcomer pass (issue #27; ../shared/notes/newcomer-pass-2026-12-20.md)."""

from __future__ import annotations

import pytest

from drivefx_core.errors import ConfigError


@pytest.fixture
def no_extractor_builds(monkeypatch):
    """Fail the test if planning builds an extractor (the slow part of planning)."""
    import drivefx_core.study.plan as plan

    def built(*_a, **_k):
        raise AssertionError("an extractor was built before --out was checked")

    monkeypatch.setattr(plan, "validate_extractor", built)


@pytest.mark.parametrize("kind", ["file", "under_a_file", "not_empty", "dev_null"])
def test_o02_a_wrong_out_is_refused_before_any_extractor_is_built(tmp_path, no_extractor_builds, kind):
    from drivefx_core.study import plan_study

    if kind == "file":
        out = tmp_path / "afile"
        out.write_text("x")
    elif kind == "under_a_file":
        (tmp_path / "afile").write_text("x")
        out = tmp_path / "afile" / "study"
    elif kind == "not_empty":
        out = tmp_path / "notes"
        out.mkdir()
        (out / "todo.txt").write_text("x")
    else:
        out = "/dev/null"
    with pytest.raises(ConfigError, match="is a file|not empty and holds no drivefx study"):
        plan_study(["nature_cnn"], steps=128, seeds=1, out=out)
    if kind == "under_a_file":
        assert not out.exists()


# -- evaluate: progress and an estimate for long evaluations (E06, H04b), its title (H05) ------

TINY = ["ppo.n_steps=64", "ppo.n_epochs=1", "eval.episodes=1", "eval.freq=0", "env.config.duration=5",
        "env.config.observation.observation_shape=[64, 64]", "train.checkpoint_freq=0",
        "train.torch_threads=1"]


@pytest.fixture(scope="module")
def tiny_trial(tmp_path_factory):
    from drivefx_core.study.run import train

    out = tmp_path_factory.mktemp("weak") / "seed_0"
    res = train("nature_cnn", steps=64, seed=0, out=out, sets=TINY)
    assert res.done
    return out


def test_h05_e06_evaluate_in_a_terminal_shows_episodes_and_a_one_line_title(tiny_trial):
    from test_progress_phases import _frames, _run_in_pty

    frames = [f for _, f in _frames(_run_in_pty(["evaluate", str(tiny_trial), "--episodes", "3"], columns=80))]
    assert any("evaluating seed_0" in f and "3/3 episodes" in f for f in frames), frames
    assert f"{tiny_trial}: 3 episodes of paper (deterministic)" in "\n".join(frames) or \
        any(f.endswith("3 episodes of paper (deterministic)") for f in frames), frames
    one = [f for _, f in _frames(_run_in_pty(["evaluate", str(tiny_trial), "--episodes", "1"], columns=200))]
    assert any(f.endswith(": 1 episode of paper (deterministic)") for f in one), one


def test_e06_a_long_evaluation_off_a_terminal_says_what_it_will_cost(capsys):
    from drivefx_core.progress import PhaseBar
    from drivefx_core.study.evaluate import _Estimate

    hook = _Estimate(100_000_000, PhaseBar("evaluating", enabled=False), say=True, say_after_s=0.0)
    hook()
    err = capsys.readouterr().err
    assert "evaluating 100,000,000 episodes: the first took" in err and "in all (Ctrl-C stops it)" in err


def test_k02_a_rerun_with_nothing_to_do_keeps_an_up_to_date_report(tmp_path, monkeypatch):
    from tiny_studies import invoke_cli, set_args

    import drivefx_core.report as report

    out = tmp_path / "study"
    args = ["compare", "nature_cnn", "--steps", "64", "--seeds", "1", "--out", str(out), *set_args(TINY)]
    first = invoke_cli(*args)
    assert first.exit_code == 0, first.output
    index = out / "report" / "index.html"
    assert index.is_file()

    def rebuilt(*_a, **_k):
        raise AssertionError("the report was rebuilt although nothing ran")

    monkeypatch.setattr(report, "report_after_compare", rebuilt)
    again = invoke_cli(*args)
    assert again.exit_code == 0, again.output
    assert "0 to run" in again.output and "up to date" in again.output, again.output
    # a newer trial file (a repair, a rerun that trained) makes it stale again
    evaluation = next(out.glob("*/seed_0/evaluation.json"))
    import os
    import time

    later = time.time() + 5
    os.utime(evaluation, (later, later))
    from drivefx_core.cli.study import _report_up_to_date

    assert _report_up_to_date(out) is None
    # so does newer report code (an upgraded or edited drivefx builds another report): date
    # the study's files and the report long ago, older than the installed code
    os.utime(index, (later + 100, later + 100))
    assert _report_up_to_date(out) == index
    for p in [*out.rglob("*")]:
        if p.is_file():
            os.utime(p, (1_000_000, 1_000_000))
    assert _report_up_to_date(out) is None
