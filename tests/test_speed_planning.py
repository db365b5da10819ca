"""'auto' speed options are decided once per arm, when the study is planned.

Every seed of an arm then runs with the same concrete values, which the trial
fingerprints and config.json record (never the literal "auto"); a rerun that
would decide differently is refused instead of mixing precisions in one arm.
"""

from __future__ import annotations

import json

import pytest

from drivefx_core.errors import ConfigError
from drivefx_core.provenance import fingerprint
from drivefx_core.study import compare, plan_study

SETS = {
    "ppo.n_steps": 64,
    "ppo.n_epochs": 1,
    "eval.episodes": 1,
    "eval.freq": 0,
    "env.config.duration": 3,
    "env.config.observation.observation_shape": [64, 64],
    "train.checkpoint_freq": 0,
    "train.torch_threads": 1,
    "extractor.features_dim": 32,
    "extractor.precision": "auto",
    "extractor.channels_last": "auto",
    "extractor.fused_adam": "auto",
}
CONCRETE = {"precision": ("fp32", "bf16"), "channels_last": (False, True), "fused_adam": (False, True)}


@pytest.fixture
def cache_dir(tmp_path, monkeypatch):
    d = tmp_path / "cache"
    monkeypatch.setenv("DRIVEFX_CACHE_DIR", str(d))
    return d


def _read(p):
    return json.loads(p.read_text())


def test_compare_records_concrete_speed_shared_by_seeds(tmp_path, cache_dir):
    out = tmp_path / "study"
    compare(["nature_cnn"], steps=64, seeds=2, out=out, overrides=SETS)
    configs = [_read(out / "nature_cnn" / f"seed_{s}" / "config.json") for s in (0, 1)]
    chosen = []
    for c in configs:
        kw = c["extractor_kwargs"]
        for k, allowed in CONCRETE.items():
            assert kw[k] in allowed, (k, kw[k])  # never "auto"
            assert c["settings"]["extractor_kwargs"][k] == kw[k]
        assert "auto" not in json.dumps(c["settings"]["extractor_kwargs"])
        assert c["fingerprint"] == fingerprint(c["settings"])
        assert c["speed_decision"]["request"] == {k: "auto" for k in CONCRETE}
        assert c["speed_decision"]["concrete"] == {k: kw[k] for k in CONCRETE}
        chosen.append({k: kw[k] for k in CONCRETE})
    assert chosen[0] == chosen[1]  # the two seeds of the arm share the decision
    status = _read(out / "nature_cnn" / "seed_0" / "status.json")
    assert status["speed"]["precision"] == chosen[0]["precision"]
    assert status["speed"]["planned"]["concrete"] == chosen[0]
    arm = _read(out / "study.json")["arms"][0]
    assert arm["speed_decision"]["concrete"] == chosen[0]


def test_rerun_reuses_the_recorded_decision_without_measuring(tmp_path, cache_dir):
    out = tmp_path / "study"
    plan = plan_study(["nature_cnn"], steps=64, seeds=1, out=out, overrides=SETS)
    from drivefx_core.study import write_study_record

    write_study_record(plan)
    cache_file = cache_dir / "speed.json"
    assert cache_file.exists()
    cache_file.unlink()  # a wiped calibration cache must not re-decide the arm
    again = plan_study(["nature_cnn"], steps=64, seeds=1, out=out, overrides=SETS)
    assert again.arms[0].speed_decision["source"] == "study record"
    assert again.specs[0].fingerprint == plan.specs[0].fingerprint
    assert not cache_file.exists()


def test_rerun_that_decides_differently_is_refused(tmp_path, cache_dir):
    out = tmp_path / "study"
    plan = plan_study(["nature_cnn"], steps=64, seeds=1, out=out, overrides=SETS)
    from drivefx_core.study import write_study_record

    write_study_record(plan)
    # the study was decided on another machine: its record names other facts and values
    rec = _read(out / "study.json")
    decision = rec["arms"][0]["speed_decision"]
    decision["machine"]["device_name"] = "another CPU"
    flipped = {"fp32": "bf16", "bf16": "fp32"}[decision["concrete"]["precision"]]
    decision["concrete"]["precision"] = flipped
    (out / "study.json").write_text(json.dumps(rec))
    with pytest.raises(ConfigError) as e:
        plan_study(["nature_cnn"], steps=64, seeds=1, out=out, overrides=SETS)
    msg = str(e.value)
    assert "\n" not in msg
    assert "nature_cnn" in msg and "precision" in msg and f"--set extractor.precision={flipped}" in msg


def test_explicit_values_need_no_decision(tmp_path, cache_dir):
    sets = {**SETS, "extractor.precision": "fp32", "extractor.channels_last": False,
            "extractor.fused_adam": False}
    plan = plan_study(["nature_cnn"], steps=64, seeds=1, out=tmp_path / "s", overrides=sets)
    assert plan.arms[0].speed_decision is None and plan.specs[0].speed_decision is None
    assert not (cache_dir / "speed.json").exists()


