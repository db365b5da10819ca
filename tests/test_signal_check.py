"""The signal check (issue #24): a blind or dead network is caught before anything trains.

The blind network is the real one that drivefx's default trained in the committed
study: mobilenet_v3_small from scratch with BatchNorm frozen at its initial
statistics (``norm=freeze``). The frames are real ``paper`` frames at the committed
protocol's 64x64, 2.0 px/m.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from drivefx_core.errors import DrivefxError
from drivefx_core.registry import get_registry
from drivefx_core.signalcheck import (
    MAX_BLIND_UPDATES,
    MIN_GRADIENT_RATIO,
    MIN_SPREAD,
    BlindExtractorError,
    check_signal,
    measure_signal,
    scenario_frames,
)
from tests.tiny_studies import invoke_cli

PROTOCOL_ENV = {"config": {"observation": {"observation_shape": [64, 64], "scaling": 2.0}}}


@pytest.fixture(scope="module")
def frames():
    return scenario_frames("paper", PROTOCOL_ENV, 64, 0), scenario_frames("paper", PROTOCOL_ENV, 64, 1)


def test_frames_are_real_distinct_and_reproducible(frames):
    a, calib = frames
    assert a.shape == (64, 1, 64, 64) and a.dtype.name == "uint8"
    assert len({f.tobytes() for f in a}) > 50  # distinct frames, not one repeated
    assert a.std() > 10  # drawn road and cars, not a blank (SDL dummy) image
    assert (scenario_frames("paper", PROTOCOL_ENV, 64, 0) == a).all()
    assert not (calib == a).all()


def test_the_blind_network_of_the_committed_study_fails_with_its_numbers_and_cause(frames):
    a, calib = frames
    report = measure_signal("mobilenet_v3_small", a, {"norm": "freeze"}, calibration_frames=calib)
    assert not report.passed()
    assert report.min_gradient_ratio < MIN_GRADIENT_RATIO / 100
    msg = report.message()
    assert "mobilenet_v3_small" in msg and "norm=freeze" in msg and "BatchNorm" in msg
    assert "threshold" in msg and "\n" not in msg
    with pytest.raises(BlindExtractorError, match="blind or dead"):
        check_signal("mobilenet_v3_small", {"norm": "freeze"}, env_options=PROTOCOL_ENV)


def test_calibrated_batchnorm_sees_and_learns(frames):
    a, calib = frames
    report = measure_signal("mobilenet_v3_small", a, {"norm": "calibrate"}, calibration_frames=calib)
    assert report.norm == "calibrate" and report.passed()
    assert report.spread_acting > MIN_SPREAD * 10
    assert report.min_gradient_ratio > MIN_GRADIENT_RATIO * 10
    # acting and learning are one function under calibrate (BatchNorm frozen after calibration)
    assert report.spread_acting == pytest.approx(report.spread_learning, rel=1e-5)


def test_a_network_that_truly_gets_no_gradient_fails(frames):
    """A layer cut off from the loss (every weight after it zero, not a zero-initialised gate)."""
    import torch

    from drivefx_core.signalcheck import build_as_ppo

    a, _ = frames
    import gymnasium as gym
    import numpy as np

    policy = build_as_ppo("nature_cnn", gym.spaces.Box(0, 255, (1, 64, 64), np.uint8), {})
    with torch.no_grad():  # the projection outputs 0: no feature moves, no gradient flows back
        policy.features_extractor.projection[0].weight.zero_()
        policy.features_extractor.projection[0].bias.fill_(-1.0)
    report = measure_signal("nature_cnn", a, policy=policy)
    assert not report.passed()
    assert "close to 0" in report.message() or "gradient" in report.message()


def test_zero_initialised_residual_gates_are_not_counted_dead(frames):
    a, calib = frames
    report = measure_signal("timm/resnet10t", a, {"norm": "calibrate"}, calibration_frames=calib)
    assert report.gated_layers, "timm's zero_init_last leaves branch convs without gradient at step 0"
    assert report.passed()


BUILT_IN = sorted(n for n in get_registry().names() if get_registry().get(n).plugin == "drivefx_plugins"
                  or n.startswith(("timm/",)) or n in ("nature_cnn", "impala_cnn", "resnet18",
                                                        "mobilenet_v3_small", "squeezenet1_1"))


@pytest.mark.parametrize("name", BUILT_IN)
def test_every_built_in_extractor_passes_with_its_defaults(name, frames):
    a, calib = frames
    report = measure_signal(name, a, {}, calibration_frames=calib)
    assert report.passed(), report.message()
    # recorded as built: BatchNorm where the backbone has it, whatever norm made of it
    # (norm=group replaces it; squeezenet1_1 and nature_cnn never had any)
    import gymnasium as gym

    from drivefx_core.extractor import DrivefxExtractor
    from drivefx_core.model.norm import has_batchnorm

    plain = DrivefxExtractor(gym.spaces.Box(0, 255, a.shape[1:], np.uint8), extractor=name, norm="freeze")
    assert report.has_batchnorm == has_batchnorm(plain.backbone), (name, report.norm)


def test_compare_refuses_a_blind_arm_before_training_and_allow_blind_overrides(tmp_path):
    out = tmp_path / "study"
    result = invoke_cli("compare", "mobilenet_v3_small", "--steps", "64", "--seeds", "1",
                        "--out", str(out), "--no-progress", "--no-report",
                        "--set", "extractor.norm=freeze", "--set", "ppo.n_steps=64",
                        "--set", "env.config.observation.observation_shape=[64, 64]",
                        "--set", "env.config.observation.scaling=2.0")
    assert result.exit_code == 2  # refused like any bad input: one line, no traceback
    lines = [ln for ln in result.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("Error: ") and "Traceback" not in result.output
    assert "blind or dead" in result.output and "--allow-blind mobilenet_v3_small" in result.output
    assert not out.exists()  # nothing planned on disk, nothing trained


def test_plan_records_the_signal_per_arm_and_norm_in_batchnorm_arms_settings(tmp_path):
    from drivefx_core.study import plan_study

    sets = ["ppo.n_steps=64", "env.config.observation.observation_shape=[64, 64]"]
    plan = plan_study(["mobilenet_v3_small", "nature_cnn"], steps=64, seeds=1, out=tmp_path / "s", sets=sets)
    arms = {a.extractor: a for a in plan.arms}
    assert arms["mobilenet_v3_small"].signal["passed"] is True
    assert arms["nature_cnn"].signal["spread_acting"] > MIN_SPREAD
    kw = {s.extractor: dict(s.extractor_kwargs) for s in plan.specs}
    assert kw["mobilenet_v3_small"]["norm"] == "group"  # a BatchNorm arm names its (auto) mode
    assert "norm" not in kw["nature_cnn"]  # arms without BatchNorm keep their fingerprints
    with pytest.raises(DrivefxError, match="--allow-blind"):
        plan_study(["mobilenet_v3_small"], steps=64, seeds=1, out=tmp_path / "t",
                   sets=[*sets, "extractor.norm=freeze"])
    plan = plan_study(["mobilenet_v3_small"], steps=64, seeds=1, out=tmp_path / "t",
                      sets=[*sets, "extractor.norm=freeze"], allow_blind=["mobilenet_v3_small"])
    assert plan.arms[0].signal["passed"] is False
    json.dumps(plan.arms[0].signal)  # JSON-able: study.json records it


def test_drivefx_check_runs_the_signal_check_and_fails_a_blind_network():
    result = invoke_cli("check", "mobilenet_v3_small", "--set", "norm=freeze", "--json")
    assert result.exit_code == 1, result.output
    rows = json.loads(result.output)
    signal = [c for r in rows for c in r["checks"] if c["check"].startswith("signal")]
    assert signal and not signal[0]["passed"] and "BatchNorm" in signal[0]["message"]


def test_train_mode_acts_blind_only_in_its_first_rollout_and_is_not_refused(frames):
    """SB3's own BatchNorm handling: running statistics at the identity act blind until the
    first update moves them to the batch statistics; the check judges acting after it."""
    a, calib = frames
    report = measure_signal("mobilenet_v3_small", a, {"norm": "train"}, calibration_frames=calib)
    assert report.norm == "train" and report.passed(), report.message()
    # the first rollout is the blind network of norm=freeze, and is recorded as such
    assert report.feature_scale_first_rollout < 1e-4
    # torchvision's MobileNetV3 BatchNorm momentum is 0.01: several updates pass before it sees
    assert 2 <= report.blind_updates <= MAX_BLIND_UPDATES
    assert report.feature_scale > 1e-3 and report.spread_acting >= MIN_SPREAD
    assert json.dumps(report.to_dict())
    # without BatchNorm nothing moves: no first-rollout numbers
    plain = measure_signal("nature_cnn", a, {"norm": "train"}, calibration_frames=calib)
    assert plain.spread_first_rollout is None
