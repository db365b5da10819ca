"""What BatchNorm does under PPO.

SB3 collects rollouts in eval mode and updates in train mode, so a BatchNorm
backbone acts with running statistics but learns with batch statistics: the
probability ratio of the first PPO epoch is then not 1, and the running
statistics drift with every minibatch. The modes:

- ``freeze``: BatchNorm always uses its running statistics (ImageNet's when
  pretrained); its affine weights still learn. Acting and learning see the same
  network. TRAP: from scratch the running statistics are their initial mean 0 /
  variance 1, every BatchNorm is an identity, and squeeze-and-excitation
  networks (MobileNetV3, LCNet, TinyNet) shrink every frame to the same
  features: blind (issue #24; the signal check catches it).
- ``auto`` (the default): ``group`` from scratch, ``freeze`` with pretrained weights.
- ``calibrate``: ``freeze`` with statistics estimated once, after SB3's
  initialisation, from real frames of the scenario (:func:`calibrate_batchnorm`;
  drivefx's trials do it, plain SB3 code calls :func:`drivefx_core.calibrate_norm`).
  Pretrained backbones keep ImageNet's statistics. Acting and learning see the
  same network. TRAP: frozen statistics do not follow the weights, and ResNet-18's
  features grow ~100x in its first PPO update, saturating the heads.
- ``train``: SB3's behaviour, batch statistics while learning, running
  statistics while acting: two different functions.
- ``group``: every BatchNorm2d becomes a GroupNorm with the same affine weights;
  no running statistics at all.

Which one is drivefx's default was decided by measurements on the paper task
(docs/extractors.md, "BatchNorm from scratch").
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import torch
from torch import nn

_BN_TYPES = (nn.BatchNorm1d, nn.BatchNorm2d, nn.BatchNorm3d, nn.SyncBatchNorm)
#: The saved norm of models trained before ``norm`` was written into every model's
#: ``policy_kwargs``: the default then.
LEGACY_NORM = "freeze"


def batchnorm_layers(module: nn.Module) -> list[nn.Module]:
    """The BatchNorm layers of ``module`` that keep running statistics, in module order."""
    return [m for m in module.modules() if isinstance(m, _BN_TYPES) and m.track_running_stats]


def has_batchnorm(module: nn.Module) -> bool:
    """Whether ``module`` holds a BatchNorm layer with running statistics."""
    return bool(batchnorm_layers(module))


def calibrate_batchnorm(module: nn.Module, batches: Iterable[torch.Tensor]) -> int:
    """Estimate every BatchNorm's running statistics of ``module`` from ``batches``.

    torch's :func:`~torch.optim.swa_utils.update_bn`: the statistics are reset and
    replaced by the average over the batches (``momentum=None``), each layer seeing
    inputs normalised by the batch statistics of the layers before it. Affine
    weights are untouched; ``module``'s train/eval mode is restored. Returns the
    number of BatchNorm layers calibrated.
    """
    from torch.optim.swa_utils import update_bn

    update_bn(batches, module)
    return len(batchnorm_layers(module))


def batchnorm_to_groupnorm(module: nn.Module, max_groups: int = 32) -> nn.Module:
    """Replace every BatchNorm2d in ``module`` (in place) by GroupNorm, keeping affine weights."""
    for name, child in list(module.named_children()):
        if isinstance(child, nn.BatchNorm2d):
            groups = math.gcd(max_groups, child.num_features)
            gn = nn.GroupNorm(groups, child.num_features, eps=child.eps, affine=child.affine)
            if child.affine:
                gn.weight.data.copy_(child.weight.data)
                gn.bias.data.copy_(child.bias.data)
            setattr(module, name, gn)
        else:
            batchnorm_to_groupnorm(child, max_groups)
    return module


def keep_batchnorm_in_eval(module: nn.Module) -> None:
    """Put every BatchNorm of ``module`` in eval mode (used after ``train()``)."""
    for m in module.modules():
        if isinstance(m, _BN_TYPES):
            m.eval()
