"""Speed options that change numerics are recorded by the trial that used them."""

from __future__ import annotations

import json

import pytest

from drivefx_core.study import train
from tests.test_study import STEPS, _overrides

pytestmark = pytest.mark.slow  # trains PPO for real


def test_trial_records_resolved_speed_settings(tmp_path):
    overrides = {**_overrides(), "extractor.precision": "bf16", "extractor.channels_last": True,
                 "extractor.fused_adam": True}
    result = train("nature_cnn", steps=STEPS, seed=0, scenario="paper", out=tmp_path / "t", overrides=overrides)
    assert result.state == "done"
    config = json.loads((tmp_path / "t" / "config.json").read_text())
    assert config["extractor_kwargs"]["precision"] == "bf16"
    assert config["extractor_kwargs"]["fused_adam"] is True
    speed = json.loads((tmp_path / "t" / "status.json").read_text())["speed"]
    assert (speed["precision"], speed["channels_last"]) == ("bf16", True)
    assert "bf16" in speed["numerics"]
    assert speed["fused_adam"] is True and speed["label"] == "bf16+channels_last+fused_adam"
    assert speed["optimizer"] == {"requested": True, "fused_adam": True}


def test_trial_records_how_the_backbone_ran(tmp_path, monkeypatch):
    """sam_msnet's blocks: C++ kernels or torch ops (DRIVEFX_SAM_KERNEL) end up in status.json."""
    from drivefx_plugins import sam_kernels

    def implementation(name: str) -> dict | None:
        result = train(name, steps=64, seed=0, scenario="paper", out=tmp_path / name,
                       overrides={**_overrides(), "ppo.n_steps": 64, "ppo.n_epochs": 1})
        assert result.state == "done", result.error
        return json.loads((tmp_path / name / "status.json").read_text())["speed"].get("implementation")

    # what the blocks really run here, seen from outside: the autograd node of a block's
    # output (the C++ kernels have their own), and the toolchain they need to build
    import shutil

    import torch

    from drivefx_plugins.sam_msnet import SamBlock

    out = SamBlock(1, 4, 7, use_sam=True)(torch.rand(1, 1, 8, 8))
    node = type(out.grad_fn.next_functions[0][0]).__name__
    want = {"_AttendAndPoolCpuBackward": "cpp", "_AttendAndPoolBackward": "torch"}[node]
    if shutil.which("ninja") and (shutil.which("c++") or shutil.which("g++")):
        assert want == "cpp"  # buildable here, so built and used
    assert implementation("sam_msnet") == {"sam_block": want}
    monkeypatch.setenv(sam_kernels.ENV_VAR, "torch")
    assert implementation("sam_msnet_3x3") == {"sam_block": "torch"}
    assert implementation("sam_msnet_nosam") is None  # no attention: nothing to choose
    assert implementation("nature_cnn") is None
