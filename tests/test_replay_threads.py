"""A replay of a trained policy runs at the trial's own torch thread count.

Some CPU kernels reduce in an order that depends on the thread count (GroupNorm's, for
one), and a trained policy's races amplify the last-bit difference: measured on the
corrected study, a reloaded GroupNorm `mobilenet_v3_small` reproduces its
evaluation.json race for race at the 1 thread it trained with, and differs in 9 of 10
races at 2 (docs/reproducing-the-paper.md, "Same settings, another CPU"). So the report's
replay and the robustness cells run at the count the trial recorded, and versions.json
records the count the trial ran with, not the one its process started with.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch

from drivefx_core.trialfolder import TrialFolder


def _trial(tmp_path: Path, config_threads: int | None, recorded: int | None) -> TrialFolder:
    folder = tmp_path / "arm" / "seed_0"
    folder.mkdir(parents=True)
    train = {} if config_threads is None else {"torch_threads": config_threads}
    (folder / "config.json").write_text(json.dumps({"config": {"train": train}}))
    if recorded is not None:
        (folder / "versions.json").write_text(json.dumps({"torch_threads": recorded}))
    return TrialFolder(folder)


@pytest.mark.parametrize(("config_threads", "recorded", "expected"), [
    (1, 2, 1),        # the trial set it: what it ran with, whatever the process started with
    (0, 2, 2),        # torch's default (0): the count versions.json recorded
    (None, 3, 3),
    (0, None, None),  # nothing recorded: unknown
])
def test_a_trials_thread_count_is_its_configs_else_its_record(tmp_path, config_threads, recorded, expected):
    assert _trial(tmp_path, config_threads, recorded).torch_threads() == expected


@pytest.fixture
def tiny_copy(tiny_robust_study, tmp_path):
    """The session's tiny trained study (trained at train.torch_threads=1), without report or media."""
    return Path(shutil.copytree(tiny_robust_study, tmp_path / "study",
                                ignore=shutil.ignore_patterns("report", "media", "checkpoints", "robustness")))


def test_the_reports_replay_runs_at_the_trials_thread_count(tiny_copy, monkeypatch):
    import drivefx_core.report.animation as animation
    from drivefx_core.report.media import record_media

    seen: list[int] = []
    play = animation.play_episode

    def spy(*args, **kwargs):  # the real replay, with the thread count it ran at noted
        seen.append(torch.get_num_threads())
        return play(*args, **kwargs)

    monkeypatch.setattr(animation, "play_episode", spy)
    before = torch.get_num_threads()
    torch.set_num_threads(2)  # a report process: torch's default on a 2-core machine
    try:
        media = record_media(tiny_copy)
        assert seen and set(seen) == {1}, seen  # each arm's trial trained at 1 thread
        assert torch.get_num_threads() == 2  # and the process gets its own count back
    finally:
        torch.set_num_threads(before)
    for arm, rec in media["arms"].items():  # the replayed race is the one evaluation.json recorded
        assert rec["steps"] == rec["evaluation_steps"], (arm, rec)


def test_robustness_cells_evaluate_at_the_trials_thread_count(tiny_copy, monkeypatch):
    import drivefx_core.robustness.cells as cells
    from drivefx_core.robustness.conditions import parse_condition

    seen: list[int] = []
    evaluate = cells.evaluate_trial

    def spy(*args, **kwargs):
        seen.append(torch.get_num_threads())
        return evaluate(*args, **kwargs)

    monkeypatch.setattr(cells, "evaluate_trial", spy)
    trial = next(tiny_copy.glob("*/seed_0"))
    job = cells.TrialJob(out=tiny_copy / "robustness", folder=trial.parent.name, seed=0, run=trial,
                         conditions=[parse_condition(perturb=["noise=1"])], episodes=1, torch_threads=2)
    before = torch.get_num_threads()
    try:
        done = cells.run_trial_cells(job)
    finally:
        torch.set_num_threads(before)
    assert done["computed"] == 1 and seen == [1]  # the trial's 1, not the job's share of 2


def test_versions_json_records_the_thread_count_the_trial_runs_with(tiny_robust_study, tmp_path):
    from drivefx_core.trial.attempt import _TrialRun
    from drivefx_core.trial.spec import TrialSpec

    meta = json.loads(next(Path(tiny_robust_study).glob("*/seed_0/config.json")).read_text())
    assert meta["config"]["train"]["torch_threads"] == 1
    spec = TrialSpec(extractor=meta["extractor"], extractor_kwargs=meta["extractor_kwargs"], seed=0,
                     out=str(tmp_path / "trial"), config=meta["config"], command=("drivefx", "train"))
    before = torch.get_num_threads()
    torch.set_num_threads(2)  # the process's count before the trial sets its own
    try:
        _TrialRun(spec).start()
        recorded = json.loads((tmp_path / "trial" / "versions.json").read_text())["torch_threads"]
    finally:
        torch.set_num_threads(before)
    assert recorded == 1
