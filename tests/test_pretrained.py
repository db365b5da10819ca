"""Pretrained weights: found, read, adapted to grey, and still there after PPO(...)."""

from __future__ import annotations

import os

import pytest
import torch
import torchvision
from safetensors.torch import save_file
from stable_baselines3 import PPO
from stable_baselines3.common.envs import FakeImageEnv

from drivefx_core import build_extractor, policy_kwargs
from drivefx_core.errors import WeightsError
from tests.conftest import assert_one_line_error, run_cli


def _fake_imagenet_resnet18(seed: int = 1) -> dict[str, torch.Tensor]:
    """A full torchvision resnet18 state dict (3-channel conv1, fc head), like the real file.

    Its BatchNorm tensors are random too: a fresh resnet18 has weight 1, bias 0, mean 0 and
    var 1 everywhere, so comparing those with a freshly built backbone would prove nothing.
    """
    torch.manual_seed(seed)
    state = torchvision.models.resnet18().state_dict()
    for key, value in state.items():
        if key.endswith(("bn1.weight", "bn2.weight", "running_var", "downsample.1.weight")):
            state[key] = torch.rand_like(value) + 0.5
        elif key.endswith(("bn1.bias", "bn2.bias", "running_mean", "downsample.1.bias")):
            state[key] = torch.randn_like(value)
    return state


def _bn_keys(state) -> list[str]:
    return [k for k in state if ".bn" in k or k.startswith("bn1.") or "downsample.1." in k]


def _env():
    return FakeImageEnv(action_dim=1, screen_height=96, screen_width=96, n_channels=1,
                        discrete=False, channel_first=True)


@pytest.mark.parametrize("fmt", ["safetensors", "pth"])
def test_pretrained_weights_survive_ppo_construction(tmp_path, fmt):
    state = _fake_imagenet_resnet18()
    path = tmp_path / f"resnet18.{fmt}"
    if fmt == "safetensors":
        save_file(state, str(path))
    else:
        torch.save(state, path)
    model = PPO("CnnPolicy", _env(), device="cpu",
                policy_kwargs=policy_kwargs("resnet18", weights=str(path), features_dim=32))
    backbone = model.policy.features_extractor.backbone.state_dict()
    # first conv: RGB kernels summed for the grey input
    assert torch.allclose(backbone["conv1.weight"], state["conv1.weight"].sum(1, keepdim=True))
    for key in ("layer1.0.conv1.weight", "layer3.0.downsample.0.weight"):
        assert torch.equal(backbone[key], state[key]), key
    # every BatchNorm tensor (affine weights and running statistics) is the file's
    bn = [k for k in _bn_keys(state) if not k.endswith("num_batches_tracked")]
    assert len(bn) == 4 * 20  # resnet18: 20 BatchNorms
    fresh = torchvision.models.resnet18().state_dict()  # what a backbone that ignored the file has
    for key in bn:
        assert not torch.equal(state[key], fresh[key]), key
        assert torch.equal(backbone[key], state[key]), key
    # ortho_init still ran on everything that is not pretrained
    proj = model.policy.features_extractor.projection[0].weight
    w = proj @ proj.T if proj.shape[0] <= proj.shape[1] else proj.T @ proj
    assert torch.allclose(w / w.diagonal().mean(), torch.eye(w.shape[0]), atol=1e-4)


def test_group_norm_keeps_the_pretrained_affine_weights(tmp_path):
    """norm='group' turns each BatchNorm into a GroupNorm with the file's weight and bias."""
    state = _fake_imagenet_resnet18()
    path = tmp_path / "resnet18.pth"
    torch.save(state, path)
    ext = build_extractor("resnet18", weights=str(path), norm="group", features_dim=32)
    backbone = dict(ext.backbone.named_modules())
    affine = [k for k in _bn_keys(state) if k.endswith(".weight")]
    assert len(affine) == 20
    for key in affine:
        module = backbone[key[: -len(".weight")]]
        assert isinstance(module, torch.nn.GroupNorm), key
        assert torch.equal(module.weight, state[key]), key
        assert torch.equal(module.bias, state[key[: -len("weight")] + "bias"]), key


def test_torchvision_cache_file_is_used(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    url = torchvision.models.ResNet18_Weights.IMAGENET1K_V1.url
    target = tmp_path / "hub" / "checkpoints" / os.path.basename(url)
    target.parent.mkdir(parents=True)
    torch.save(_fake_imagenet_resnet18(2), target)
    ext = build_extractor("resnet18", pretrained=True, features_dim=32)
    assert ext.weights_file == str(target)


def test_missing_weights_say_where_they_were_looked_for(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    monkeypatch.setenv("DRIVEFX_WEIGHTS_DIR", str(tmp_path / "w"))
    with pytest.raises(WeightsError, match="looked in: .*resnet18.safetensors.*hub/checkpoints") as e:
        build_extractor("resnet18", pretrained=True)
    assert "never downloads" in str(e.value)
    with pytest.raises(WeightsError, match="does not exist"):
        build_extractor("resnet18", weights=str(tmp_path / "nope.pth"))


def test_corrupt_and_mismatched_weights(tmp_path):
    bad = tmp_path / "resnet18.pth"
    bad.write_bytes(b"this is not a checkpoint")
    with pytest.raises(WeightsError, match="corrupt"):
        build_extractor("resnet18", weights=str(bad))
    other = tmp_path / "squeeze.pth"
    torch.save(torchvision.models.squeezenet1_1().state_dict(), other)
    with pytest.raises(WeightsError, match="does not fit 'resnet18'"):
        build_extractor("resnet18", weights=str(other))


def test_weights_errors_from_cli_are_one_line(tmp_path):
    env = {"TORCH_HOME": str(tmp_path / "torch"), "DRIVEFX_WEIGHTS_DIR": str(tmp_path / "w")}
    assert_one_line_error(run_cli("describe", "resnet18", "--pretrained", env=env), "no imagenet weights")
    (tmp_path / "w").mkdir()
    (tmp_path / "w" / "resnet18.safetensors").write_bytes(b"\x00garbage")
    assert_one_line_error(run_cli("describe", "resnet18", "--pretrained", env=env), "corrupt")


def test_saved_pretrained_model_reloads_without_the_weights_file(tmp_path):
    from drivefx_core import loading_saved_model

    path = tmp_path / "w.pth"
    torch.save(_fake_imagenet_resnet18(), path)
    model = PPO("CnnPolicy", _env(), n_steps=8, batch_size=8, n_epochs=1, device="cpu",
                policy_kwargs=policy_kwargs("resnet18", weights=str(path), features_dim=32))
    model.save(tmp_path / "m.zip")
    path.unlink()
    with loading_saved_model():
        loaded = PPO.load(tmp_path / "m.zip", device="cpu")
    a = model.policy.features_extractor.backbone.conv1.weight
    assert torch.equal(a, loaded.policy.features_extractor.backbone.conv1.weight)
