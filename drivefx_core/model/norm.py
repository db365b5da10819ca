"""What BatchNorm does under PPO.

SB3 collects rollouts in eval mode and updates in train mode, so a BatchNorm
backbone acts with running statistics but learns with batch statistics: the
probability ratio of the first PPO epoch is then not 1, and the running
statistics drift with every minibatch. The modes:

- ``freeze`` (default): BatchNorm always uses its running statistics (ImageNet's
  when pretrained); its affine weights still learn. Acting and learning see the
  same network.
- ``train``: SB3's behaviour, batch statistics while learning.
- ``group``: every BatchNorm2d becomes a GroupNorm with the same affine weights;
  no running statistics at all.
"""

from __future__ import annotations

import math

from torch import nn

_BN_TYPES = (nn.BatchNorm1d, nn.BatchNorm2d, nn.BatchNorm3d, nn.SyncBatchNorm)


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
