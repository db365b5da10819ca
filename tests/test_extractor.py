"""DrivefxExtractor: observation spaces, options, BatchNorm modes, plain-SB3 use."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
import torchvision
from stable_baselines3 import PPO
from stable_baselines3.common.envs import FakeImageEnv
from torch import nn

from drivefx_core import build_extractor, calibrate_norm, policy_kwargs
from drivefx_core.errors import ConfigError, ObservationSpaceError, UnknownExtractorError
from tests.conftest import assert_one_line_error, run_cli


def box(shape, dtype=np.uint8, low=0, high=255):
    return gym.spaces.Box(low, high, shape, dtype)


@pytest.mark.parametrize(
    ("space", "needle"),
    [
        (box((1, 150, 150), np.float32, 0.0, 1.0), "uint8"),
        (box((150, 150, 1)), "channel-last"),
        (box((1, 32, 32)), "at least 64x64"),
        (gym.spaces.Box(0, 1, (8,), np.float32), "3-D image Box"),
    ],
)
def test_unsupported_observation_spaces_are_refused(space, needle):
    with pytest.raises(ObservationSpaceError, match=needle) as info:
        build_extractor("nature_cnn", space)
    assert "\n" not in str(info.value)


def test_too_small_observation_from_cli_is_one_line():
    assert_one_line_error(run_cli("describe", "nature_cnn", "--size", "32"), "at least 64x64")


@pytest.mark.parametrize("shape", [(1, 64, 64), (4, 150, 150), (3, 96, 128)])
def test_any_stack_and_size_from_64(shape):
    ext = build_extractor("nature_cnn", box(shape), features_dim=32)
    out = ext(torch.rand(2, *shape))
    assert out.shape == (2, 32)


def test_unknown_option_lists_accepted_ones():
    with pytest.raises(ConfigError, match="no option 'depth'.*Accepted options: features_dim"):
        policy_kwargs("nature_cnn", depth=3)
    with pytest.raises(ConfigError, match="Did you mean: widths"):
        policy_kwargs("sam_msnet", width=(4, 8, 8))


def test_bad_norm_mode_and_features_dim():
    with pytest.raises(ConfigError, match="auto, group, calibrate, freeze, train"):
        policy_kwargs("resnet18", norm="batch")
    with pytest.raises(ConfigError, match="positive integer"):
        policy_kwargs("resnet18", features_dim=0)


def test_policy_kwargs_fails_fast_on_unknown_name():
    with pytest.raises(UnknownExtractorError, match="Did you mean: nature_cnn"):
        policy_kwargs("natur_cnn")


def test_policy_kwargs_pin_identical_heads():
    a, b = policy_kwargs("nature_cnn"), policy_kwargs("resnet18")
    assert a["net_arch"] == b["net_arch"] == {"pi": [64, 64], "vf": [64, 64]}


def _bn(module: nn.Module) -> list[nn.BatchNorm2d]:
    return [m for m in module.modules() if isinstance(m, nn.BatchNorm2d)]


def test_batchnorm_freeze_survives_train():
    ext = build_extractor("resnet18", norm="freeze")
    ext.train()
    assert ext.norm == "freeze"
    assert _bn(ext) and all(not m.training for m in _bn(ext))
    before = _bn(ext)[0].running_mean.clone()
    ext(torch.rand(4, 1, 150, 150))
    assert torch.equal(before, _bn(ext)[0].running_mean)  # statistics do not drift


def test_the_default_is_group_from_scratch_and_freeze_with_pretrained_weights(tmp_path):
    ext = build_extractor("resnet18")
    assert ext.norm == "group" and not _bn(ext)  # norm=auto: GroupNorm from scratch
    path = tmp_path / "r18.pth"
    torch.save(torchvision.models.resnet18().state_dict(), path)
    pre = build_extractor("resnet18", weights=str(path))
    assert pre.norm == "freeze" and _bn(pre)  # ImageNet's statistics kept
    assert policy_kwargs("resnet18")["features_extractor_kwargs"]["norm"] == "group"  # saved concrete


def test_calibrate_estimates_statistics_once_then_freezes_them():
    ext = build_extractor("resnet18", norm="calibrate")
    assert ext.norm == "calibrate" and ext.needs_calibration
    with pytest.raises(ConfigError, match="calibrate_norm"):
        ext(torch.rand(2, 1, 150, 150))  # uncalibrated: refused, never silently blind
    frames = (torch.rand(8, 1, 150, 150) * 255).to(torch.uint8).numpy()
    assert calibrate_norm(ext, frames) == len(_bn(ext))
    assert not ext.needs_calibration
    first = _bn(ext)[0]
    assert not torch.equal(first.running_var, torch.ones_like(first.running_var))
    ext.train()
    assert all(not m.training for m in _bn(ext))  # frozen: acting and learning see one function
    before = first.running_mean.clone()
    ext(torch.rand(4, 1, 150, 150))
    assert torch.equal(before, first.running_mean)
    assert calibrate_norm(ext, frames) == 0  # once only
    assert int(ext.state_dict()["norm_calibrated"]) == 1  # saved with the model


def test_calibrate_is_a_no_op_without_batchnorm_or_with_pretrained_statistics():
    ext = build_extractor("nature_cnn", norm="calibrate")
    assert not ext.needs_calibration and "norm_calibrated" not in ext.state_dict()
    ext(torch.rand(2, 1, 150, 150))


def test_batchnorm_train_and_group_modes():
    ext = build_extractor("resnet18", norm="train")
    ext.train()
    assert all(m.training for m in _bn(ext))
    grouped = build_extractor("resnet18", norm="group")
    assert not _bn(grouped)
    assert any(isinstance(m, nn.GroupNorm) for m in grouped.modules())


@pytest.mark.slow
def test_plain_sb3_ppo_with_policy_kwargs():
    env = FakeImageEnv(action_dim=1, screen_height=96, screen_width=96, n_channels=1,
                       discrete=False, channel_first=True)
    model = PPO("CnnPolicy", env, n_steps=16, batch_size=8, n_epochs=1, device="cpu",
                policy_kwargs=policy_kwargs("nature_cnn", features_dim=32))
    model.learn(16)
    assert type(model.policy.features_extractor).__module__ == "drivefx_core.extractor"
