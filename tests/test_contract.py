"""Every registered extractor passes the contract kit.

The parameter list comes from the live registry, so an installed plugin
(the example plugin included) is tested because it is registered.
"""

from __future__ import annotations

import pytest
import torch
import torchvision

from drivefx_core import get_registry
from drivefx_core.testing import check_extractor, contract_checks

NAMES = get_registry().names()


@pytest.mark.slow
@pytest.mark.parametrize("name", NAMES)
def test_contract(name):
    report = check_extractor(name)
    assert report.passed == contract_checks()


@pytest.mark.slow
@pytest.mark.parametrize("name", ["resnet18", "mobilenet_v3_small", "squeezenet1_1"])
def test_contract_with_pretrained_weights(name, tmp_path):
    torch.manual_seed(0)
    path = tmp_path / f"{name}.pth"
    model = getattr(torchvision.models, name)()
    # statistics of real inputs, as trained weights have (a freshly built network's BatchNorm
    # statistics, mean 0 / variance 1, make a pretrained MobileNet blind: the signal check says so)
    torch.optim.swa_utils.update_bn([torch.rand(8, 3, 150, 150) for _ in range(2)], model)
    torch.save(model.state_dict(), path)
    check_extractor(name, weights=str(path))


def test_the_kit_catches_a_broken_extractor():
    from torch import nn

    from drivefx_core import ExtractorSpec, hookimpl

    class Frozen(nn.Module):
        def __init__(self, ctx):
            super().__init__()
            self.used = nn.Conv2d(ctx.in_channels, 4, 8, 8)
            self.unused = nn.Linear(3, 3)  # never reached by forward: no gradient

        def forward(self, x):
            return self.used(x)

    class Plugin:
        @hookimpl
        def register_extractors(self, register):
            register(ExtractorSpec(name="kit_bad", family="t", summary="s", factory=Frozen))

    with get_registry().plugin(Plugin(), name="kit-bad"), pytest.raises(AssertionError, match="no gradient.*unused"):
        check_extractor("kit_bad", ppo=False)


def test_the_kit_catches_an_extractor_that_mixes_the_samples_of_a_batch():
    """A forward that uses the batch (here: subtracts the batch mean, as BatchNorm left in train
    mode would) fails batch-1 vs batch-N, while float noise between kernels does not (above)."""
    from torch import nn

    from drivefx_core import ExtractorSpec, hookimpl

    class BatchMixer(nn.Module):
        def __init__(self, ctx):
            super().__init__()
            self.conv = nn.Conv2d(ctx.in_channels, 4, 8, 8)

        def forward(self, x):
            y = self.conv(x)
            return y - y.mean(0, keepdim=True)

    class Plugin:
        @hookimpl
        def register_extractors(self, register):
            register(ExtractorSpec(name="kit_mixer", family="t", summary="s", factory=BatchMixer))

    with get_registry().plugin(Plugin(), name="kit-mixer"), \
            pytest.raises(AssertionError, match=r"batch-1 vs batch-N.*mix the samples"):
        check_extractor("kit_mixer", ppo=False)
