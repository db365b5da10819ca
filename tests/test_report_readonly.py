"""The report only reads (issue #26): no env step, no network, the same bytes from the same files.

What a report shows is recorded when the work is done: the cost of each arm at planning
(``study.json``'s ``arms[i].cost``), the scripted baselines by compare (``baselines.json``),
the replayed episodes by ``record_media`` (``STUDY/media/``). Missing data is named with the
command that records it, and nothing is computed behind the user's back.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from drivefx_core.report import build_report
from tests.tiny_studies import EXTRACTORS, REPS

REPO = Path(__file__).resolve().parents[1]
COMMITTED = REPO / "results" / "paper-cpu"


def _no_work(monkeypatch) -> None:
    """Make every env construction, network build and model load raise."""
    import gymnasium
    import stable_baselines3

    import drivefx_core.extractor as sb3_glue
    import drivefx_core.model.extractor as model_extractor
    import drivefx_core.scenarios as scenarios
    import drivefx_core.scenarios.make as make

    def refuse(*_a, **_k):
        raise AssertionError("the report did work: it built an env, a network or loaded a model")

    monkeypatch.setattr(gymnasium, "make", refuse)
    monkeypatch.setattr(scenarios, "make_env", refuse)
    monkeypatch.setattr(make, "make_env", refuse)
    monkeypatch.setattr(scenarios, "make_vec_env", refuse)
    monkeypatch.setattr(model_extractor.ConcreteExtractor, "__init__", refuse)
    monkeypatch.setattr(sb3_glue.DrivefxExtractor, "__init__", refuse)
    monkeypatch.setattr(stable_baselines3.PPO, "load", refuse)


def _report_bytes(study: Path) -> tuple[bytes, bytes]:
    return (study / "report" / "report.md").read_bytes(), (study / "report" / "report.json").read_bytes()


@pytest.fixture
def tiny_copy(tiny_robust_study, tmp_path):
    """The session's tiny trained study (models included), copied without report or media."""
    return Path(shutil.copytree(tiny_robust_study, tmp_path / "study",
                                ignore=shutil.ignore_patterns("report", "media", "checkpoints")))


def test_a_real_studys_report_runs_no_env_builds_no_network_and_repeats_byte_for_byte(tiny_copy, monkeypatch):
    assert list(tiny_copy.rglob("model.zip")), "the tiny study has models a report could replay"
    _no_work(monkeypatch)
    first = build_report(tiny_copy, reps=REPS)
    one = _report_bytes(tiny_copy)
    build_report(tiny_copy, reps=REPS)
    assert _report_bytes(tiny_copy) == one
    rec = first.data
    assert "created" not in rec
    # the cost is what planning recorded in study.json, not a measurement of the report
    arms = {a["label"]: a for a in json.loads((tiny_copy / "study.json").read_text())["arms"]}
    for arm in EXTRACTORS:
        assert rec["cost"][arm] == arms[arm]["cost"]
        assert rec["cost"][arm]["params"] > 0 and rec["cost"][arm]["latency_ms"] > 0
    # no media recorded: said so, with the command that records them; nothing replayed
    assert isinstance(rec["media"], str) and "--media" in rec["media"]
    assert any("No animation or attention map: not recorded" in w for w in first.warnings)
    assert not (tiny_copy / "media").exists() and not list((tiny_copy / "report").glob("*.gif"))


def test_recorded_media_are_shown_and_the_report_still_repeats(tiny_copy, monkeypatch):
    from drivefx_core.report.media import MEDIA_DIR, MEDIA_FILE, record_media

    record_media(tiny_copy)  # the work (compare does it before its report)
    media = json.loads((tiny_copy / MEDIA_DIR / MEDIA_FILE).read_text())
    assert set(media["arms"]) == set(EXTRACTORS) and media["files"]
    _no_work(monkeypatch)
    rep = build_report(tiny_copy, reps=REPS)
    one = _report_bytes(tiny_copy)
    build_report(tiny_copy, reps=REPS)
    assert _report_bytes(tiny_copy) == one
    for name in media["files"]:  # the recorded files, byte for byte
        assert (tiny_copy / "report" / name).read_bytes() == (tiny_copy / MEDIA_DIR / name).read_bytes()
    assert rep.data["media"]["sam_msnet"]["gif"]["file"] in media["files"]


def test_missing_baselines_and_costs_are_named_with_the_command(tiny_copy, monkeypatch):
    (tiny_copy / "baselines.json").unlink()
    record = json.loads((tiny_copy / "study.json").read_text())
    for a in record["arms"]:
        a.pop("cost", None)  # a study planned before drivefx recorded costs
    (tiny_copy / "study.json").write_text(json.dumps(record))
    _no_work(monkeypatch)
    rep = build_report(tiny_copy, reps=REPS)
    assert not (tiny_copy / "baselines.json").exists()  # not played behind the user's back
    text = " ".join(rep.warnings)
    assert "No random or lane-keeper baseline: not recorded (no baselines.json)" in text
    assert "drivefx compare" in text
    for arm in EXTRACTORS:
        c = rep.data["cost"][arm]
        assert c["command"] == f"drivefx bench {arm} --no-env --no-ppo --no-memory" and "missing" in c
    md = (tiny_copy / "report" / "report.md").read_text()
    assert "not recorded" in md and f"drivefx bench {EXTRACTORS[0]} --no-env --no-ppo --no-memory" in md


def test_the_committed_studys_report_twice_is_byte_identical(tmp_path, monkeypatch):
    """`drivefx report results/paper-cpu` twice: the same report.md and report.json, and, from
    the small files alone, the committed report's statistics."""
    from click.testing import CliRunner

    from drivefx_core.cli.main import cli

    copy = Path(shutil.copytree(COMMITTED, tmp_path / "paper-cpu", ignore=shutil.ignore_patterns("report")))
    _no_work(monkeypatch)
    outs = []
    for _ in range(2):
        res = CliRunner().invoke(cli, ["report", str(copy)])
        assert res.exit_code == 0, res.output
        outs.append(_report_bytes(copy))
    assert outs[0] == outs[1]
    rec = json.loads(outs[0][1])
    committed = json.loads((COMMITTED / "report" / "report.json").read_text())
    for key in ("metrics", "baselines", "seed_power", "trials"):
        assert rec[key] == committed[key], key
    # an arm whose cost the study recorded at planning has it, as committed; one planned before
    # drivefx recorded costs (the pre-correction study) says it is missing, with the command
    recorded = {a["label"]: a.get("cost") for a in json.loads((COMMITTED / "study.json").read_text())["arms"]}
    for arm, c in rec["cost"].items():
        if recorded.get(arm):
            assert c == committed["cost"][arm] and "missing" not in c, arm
        else:
            assert "missing" in c and "command" in c, arm
