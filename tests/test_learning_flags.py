"""The report names seeds whose files show a network that could not learn (issue #24)."""

from __future__ import annotations

from drivefx_core.report.diagnostics import (
    FLAT_EXPLAINED_VARIANCE,
    WARMUP_UPDATES,
    diagnostics_blocks,
    learning_flags,
)
from drivefx_core.report.document import to_markdown


def _ppo(ev: list[float]) -> list[dict[str, str]]:
    return [{"time/total_timesteps": str(512 * (i + 1)), "train/explained_variance": str(v)}
            for i, v in enumerate(ev)]


def _diag(first: list[float]) -> list[dict[str, str]]:
    return [{"timesteps": str(512 * (i + 1)), "grad_ratio_first": str(v)} for i, v in enumerate(first)]


def test_a_value_function_that_never_explains_anything_is_flagged():
    flat = _ppo([0.3] * WARMUP_UPDATES + [0.0, -1e-7, FLAT_EXPLAINED_VARIANCE] * 10)
    assert learning_flags(flat, []) == [
        f"value function explained nothing (explained variance <= {FLAT_EXPLAINED_VARIANCE:g} "
        f"in all 30 updates after the first {WARMUP_UPDATES})"]
    # one update where it explains something: it learns, nothing is flagged
    learns = _ppo([0.0] * WARMUP_UPDATES + [0.0] * 29 + [0.2])
    assert learning_flags(learns, []) == []
    # the warm-up alone is never judged
    assert learning_flags(_ppo([0.0] * WARMUP_UPDATES), []) == []


def test_a_first_layer_without_gradient_is_flagged_when_it_lasts():
    # resnet18 under frozen statistics: gradient at update 1, exactly 0 from update 2 on
    dead = _diag([5e-9] + [0.0] * 9)
    (flag,) = learning_flags([], dead)
    assert flag.startswith("first layer got no gradient") and "9 of 9 updates" in flag
    # a few quiet updates among healthy ones are not a dead layer
    assert learning_flags([], _diag([1e-2] + [1e-2] * 6 + [0.0] * 3)) == []


def test_the_flags_are_in_the_report_section():
    rec = {"recorded": True, "tail": 10, "arms": [
        {"label": "resnet18", "signal": {"recorded": 0}, "values": {}, "curves": {},
         "flags": {"0": ["first layer got no gradient (x)"], "1": ["first layer got no gradient (x)"]}},
        {"label": "nature_cnn", "signal": {"recorded": 0}, "values": {}, "curves": {}, "flags": {}}]}
    md = to_markdown(diagnostics_blocks(rec))
    assert "- `resnet18` seeds 0, 1: first layer got no gradient (x)" in md
    assert "nature_cnn` seed" not in md
    rec["arms"][0]["flags"] = {}
    assert "No seed's files show" in to_markdown(diagnostics_blocks(rec))


def test_compare_says_it_when_a_finished_trial_could_not_learn(tmp_path):
    """The done line of `compare`/`train` carries the flags of the trial's own logs."""
    import csv

    from drivefx_core.cli.study import _result_line
    from drivefx_core.trial import TrialResult
    from drivefx_core.trialfolder import PROGRESS_FILE

    def trial(ev: list[float]) -> TrialResult:
        folder = tmp_path / f"t{len(list(tmp_path.iterdir()))}"
        folder.mkdir()
        with open(folder / PROGRESS_FILE, "w", newline="") as f:
            w = csv.DictWriter(f, ["time/total_timesteps", "train/explained_variance"])
            w.writeheader()
            w.writerows(_ppo(ev))
        return TrialResult(label="resnet18", extractor="resnet18", seed=0, out=str(folder), state="done",
                           evaluation={"mean_return": 15.2, "mean_survival_s": 3.6, "crash_rate": 0.0},
                           train_seconds=5330.0)

    flat = _result_line(trial([0.0] * 40)).splitlines()
    assert len(flat) == 2 and flat[0].startswith("  done    resnet18 seed 0: return 15.20")
    assert flat[1].strip().startswith("could not learn? value function explained nothing")
    assert len(_result_line(trial([0.0] * 10 + [0.4] * 30)).splitlines()) == 1
    # a folder without logs (e.g. exported elsewhere) says nothing extra
    gone = trial([])
    (tmp_path / gone.out.split("/")[-1] / PROGRESS_FILE).unlink()
    assert len(_result_line(gone).splitlines()) == 1
